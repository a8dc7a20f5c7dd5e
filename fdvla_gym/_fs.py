"""Small filesystem helpers: atomic writes, file modes that honour the umask, file digests,
and JSON-ready values. The one place in the package that writes a file atomically."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

TMP_SUFFIX = ".tmp-fdvla"  # an interrupted atomic write leaves at most a file with this suffix


def current_umask() -> int:
    """The process umask (read without changing it for longer than one call)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def honour_umask(path: str | Path) -> None:
    """Give a file the mode a plain ``open(path, "w")`` would: ``0o666 & ~umask``.

    ``tempfile.mkstemp`` and safetensors' atomic writes create files ``0600`` whatever the
    umask; call this on such a file (before renaming it into place).
    """
    os.chmod(path, 0o666 & ~current_umask())


def file_digest(path: str | Path, chunk: int = 1 << 20) -> str:
    """The sha256 of a file's bytes, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def file_record(path: str | Path) -> dict[str, int | str]:
    """``{"bytes": size, "sha256": digest}`` of a file (what checkpoint manifests store)."""
    return {"bytes": Path(path).stat().st_size, "sha256": file_digest(path)}


def fsync_dir(path: Path) -> None:
    """fsync a directory so that a rename inside it survives a power cut (best effort)."""
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp_path)``, fsync the result and ``os.replace`` it onto ``path``.

    Readers see either the old file or the complete new one, never a partial file; a crash
    leaves at most a ``*.tmp-fdvla`` file that :class:`LeRobotV3Writer` removes on reopen.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=path.name + ".", suffix=TMP_SUFFIX, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        honour_umask(tmp)  # mkstemp makes it 0600; the dataset gets the umask's mode
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    fsync_dir(path.parent)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Atomically replace ``path`` with ``data``."""
    atomic_write(path, lambda tmp: tmp.write_bytes(data))


def atomic_write_text(path: str | Path, text: str) -> None:
    """Atomically replace ``path`` with ``text`` (UTF-8)."""
    atomic_write(Path(path), lambda tmp: tmp.write_text(text))


def atomic_write_json(path: str | Path, payload: Any, **dumps: Any) -> None:
    """Atomically replace ``path`` with ``json.dumps(payload, **dumps)``."""
    atomic_write_text(path, json.dumps(payload, **dumps))


def jsonable(value: Any, strict: bool = True) -> Any:
    """``value`` with numpy / torch scalars and arrays (anything with ``tolist``), tuples and
    mappings turned into JSON types, recursively. An object of another type: its ``vars()``
    when it has them; otherwise ``TypeError`` (``strict``) or the value unchanged."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, Mapping):
        return {str(k): jsonable(v, strict) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v, strict) for v in value]
    if hasattr(value, "tolist"):  # numpy arrays and scalars, torch tensors
        return value.tolist()
    if hasattr(value, "__dict__"):
        return jsonable(vars(value), strict)
    if strict:
        raise TypeError(f"cannot store {type(value)} as JSON")
    return value
