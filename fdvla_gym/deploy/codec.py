"""msgpack with numpy arrays, in openpi's ``msgpack_numpy`` encoding; never pickle.

Array encoding (the same as openpi-client's ``msgpack_numpy``; the request and reply envelopes
of :mod:`fdvla_gym.deploy.server` are this project's own, so an openpi client or server is not
a drop-in peer)::

    np.ndarray -> {b"__ndarray__": True, b"data": <raw bytes>, b"dtype": dtype.str, b"shape": shape}
    np.generic -> {b"__npgeneric__": True, b"data": <python scalar>, b"dtype": dtype.str}

Object, void and complex dtypes are refused on both sides (``dtype.kind`` in ``"OVc"``): an
object array cannot be sent without pickle, and a decoded message never builds one. A decoded
array is a writable copy whose byte count is checked against ``dtype`` and ``shape``.

Decoding is bounded in time and memory per frame whatever the frame holds: msgpack's
``max_*_len`` limits (a header claiming more is refused before anything is built), at most
:data:`MAX_ELEMENTS` list items and map entries in all, :data:`MAX_DEPTH` levels of nesting, no
msgpack extension types; binary data up to the frame's own size.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

REFUSED_KINDS = ("O", "V", "c")
MAX_ELEMENTS = 100_000  # list items + map entries per message (an observation has ~50)
MAX_ARRAY_LEN = 4096  # one list
MAX_MAP_LEN = 1024  # one map
MAX_STR_LEN = 2**16  # one string (an instruction, a dtype, a name)
MAX_DEPTH = 32
NDARRAY_KEY = b"__ndarray__"
NPGENERIC_KEY = b"__npgeneric__"


class CodecError(ValueError):
    """A message that cannot be encoded or decoded (bad msgpack, refused dtype, bad array)."""


def _check_dtype(dtype: np.dtype) -> None:
    if dtype.kind in REFUSED_KINDS or dtype.hasobject:
        raise CodecError(
            f"numpy dtype {dtype.str!r} is not allowed on the wire (object/void/complex)"
        )


def pack_array(obj: Any) -> Any:
    """msgpack ``default`` hook: numpy arrays and scalars -> openpi's array maps."""
    if isinstance(obj, (np.ndarray, np.generic)):
        _check_dtype(obj.dtype)
    if isinstance(obj, np.ndarray):
        return {  # tobytes() is C order whatever the memory layout
            NDARRAY_KEY: True,
            b"data": obj.tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": obj.shape,
        }
    if isinstance(obj, np.generic):
        return {NPGENERIC_KEY: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise CodecError(f"cannot encode an object of type {type(obj).__name__} (no pickle)")


def _decode_dtype(raw: Any) -> np.dtype:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    if not isinstance(raw, str):
        raise CodecError(f"array dtype must be a string, got {type(raw).__name__}")
    try:
        dtype = np.dtype(raw)
    except TypeError as err:
        raise CodecError(f"unknown array dtype {raw!r}") from err
    _check_dtype(dtype)
    return dtype


def unpack_array(obj: dict) -> Any:
    """msgpack ``object_hook``: openpi's array maps -> numpy (validated, writable copies)."""
    if NDARRAY_KEY in obj:
        dtype = _decode_dtype(obj.get(b"dtype"))
        shape = obj.get(b"shape")
        data = obj.get(b"data")
        if not isinstance(shape, (list, tuple)) or not all(
            isinstance(s, int) and s >= 0 for s in shape
        ):
            raise CodecError(f"array shape must be a list of non-negative ints, got {shape!r}")
        if not isinstance(data, bytes):
            raise CodecError("array data must be bytes")
        expected = math.prod(shape) * dtype.itemsize
        if len(data) != expected:
            raise CodecError(
                f"array of shape {tuple(shape)} and dtype {dtype.str} needs {expected} bytes, got {len(data)}"
            )
        return np.frombuffer(data, dtype=dtype).reshape(tuple(shape)).copy()
    if NPGENERIC_KEY in obj:
        dtype = _decode_dtype(obj.get(b"dtype"))
        try:
            return dtype.type(obj.get(b"data"))
        except (TypeError, ValueError) as err:
            raise CodecError(f"bad numpy scalar of dtype {dtype.str}: {err}") from err
    return obj


def packb(obj: Any) -> bytes:
    """Encode ``obj`` (dicts, lists, str, bytes, numbers, numpy arrays) to msgpack bytes."""
    try:
        return msgpack.packb(obj, default=pack_array, use_bin_type=True)
    except CodecError:
        raise
    except (TypeError, ValueError, OverflowError) as err:
        raise CodecError(f"cannot encode message: {err}") from err


def unpackb(data: bytes, max_bytes: int | None = None) -> Any:
    """Decode msgpack bytes; raises :class:`CodecError` (never anything else) on bad input,
    including frames past the size, element-count or nesting limits (see the module doc)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError(f"expected a binary frame, got {type(data).__name__}")
    if max_bytes is not None and len(data) > max_bytes:
        raise CodecError(f"message of {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    budget = [MAX_ELEMENTS]

    def spend(n: int) -> None:
        budget[0] -= n
        if budget[0] < 0:
            raise CodecError(f"message holds more than {MAX_ELEMENTS} list items and map entries")

    def on_list(items: list) -> list:
        spend(len(items))
        return items

    def on_map(obj: dict) -> Any:
        spend(len(obj))
        return unpack_array(obj)

    try:
        out = msgpack.unpackb(
            bytes(data), object_hook=on_map, list_hook=on_list, raw=False,
            max_bin_len=len(data), max_str_len=MAX_STR_LEN, max_array_len=MAX_ARRAY_LEN,
            max_map_len=MAX_MAP_LEN, max_ext_len=0,
        )  # fmt: skip
    except CodecError:
        raise
    except Exception as err:  # msgpack raises many types (ExtraData, FormatError, ValueError...)
        raise CodecError(f"malformed msgpack message: {type(err).__name__}: {err}") from err
    _check_depth(out)
    return out


def _check_depth(obj: Any) -> None:
    """Refuse more than :data:`MAX_DEPTH` levels of lists and maps (walks at most
    :data:`MAX_ELEMENTS` items: the element limit bounds it)."""
    stack = [(obj, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, (list, dict)):
            if depth > MAX_DEPTH:
                raise CodecError(f"message nests lists and maps deeper than {MAX_DEPTH} levels")
            values = item.values() if isinstance(item, dict) else item
            stack.extend((v, depth + 1) for v in values)
