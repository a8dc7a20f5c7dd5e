"""The wire codec: openpi's msgpack_numpy layout, validated decoding, no object arrays."""

import msgpack
import numpy as np
import pytest

from fdvla_gym.deploy import codec


@pytest.mark.parametrize(
    "arr",
    [
        np.arange(12, dtype=np.float32).reshape(3, 4),
        np.zeros((2, 128, 128, 3), np.uint8),
        np.array([1, -2, 3], np.int64),
        np.array(True),
        np.zeros((0, 7), np.float64),
        np.arange(6, dtype=">f8").reshape(2, 3),
    ],
)
def test_arrays_roundtrip_with_dtype_and_shape(arr):
    out = codec.unpackb(codec.packb({"x": arr, "nested": {"y": [arr]}}))
    for got in (out["x"], out["nested"]["y"][0]):
        assert got.dtype == arr.dtype and got.shape == arr.shape
        np.testing.assert_array_equal(got, arr)
        assert got.flags.writeable  # a copy, not a view on the message buffer


def test_encoding_is_openpi_msgpack_numpy_layout():
    arr = np.arange(6, dtype=np.float32).reshape(2, 3)
    raw = msgpack.unpackb(codec.packb({"a": arr, "s": np.float32(1.5)}))
    assert raw["a"] == {
        b"__ndarray__": True,
        b"data": arr.tobytes(),
        b"dtype": "<f4",
        b"shape": [2, 3],
    }
    assert raw["s"] == {b"__npgeneric__": True, b"data": 1.5, b"dtype": "<f4"}
    # and a message built the openpi way decodes here
    openpi_style = msgpack.packb(
        {
            "obs": {
                b"__ndarray__": True,
                b"data": arr.tobytes(),
                b"dtype": arr.dtype.str,
                b"shape": arr.shape,
            }
        }
    )
    np.testing.assert_array_equal(codec.unpackb(openpi_style)["obs"], arr)


def test_numpy_scalars_roundtrip():
    out = codec.unpackb(codec.packb({"i": np.int16(-3), "f": np.float32(2.5)}))
    assert out["i"] == -3 and out["i"].dtype == np.int16
    assert out["f"] == 2.5 and out["f"].dtype == np.float32


def test_object_dtype_refused_on_encode():
    with pytest.raises(codec.CodecError, match="not allowed"):
        codec.packb({"x": np.array([{"a": 1}], dtype=object)})


@pytest.mark.parametrize("dtype", ["|O", "|V8", "<c16"])
def test_object_void_complex_refused_on_decode(dtype):
    msg = msgpack.packb(
        {"x": {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": dtype, b"shape": [1]}}
    )
    with pytest.raises(codec.CodecError, match="not allowed"):
        codec.unpackb(msg)


def test_byte_count_mismatch_refused():
    msg = msgpack.packb(
        {"x": {b"__ndarray__": True, b"data": b"\0" * 7, b"dtype": "<f4", b"shape": [2]}}
    )
    with pytest.raises(codec.CodecError, match="needs 8 bytes, got 7"):
        codec.unpackb(msg)


@pytest.mark.parametrize("junk", [b"\xc1", b"\x92\x01", b"\x80\x03trailing", "text"])
def test_malformed_input_raises_codec_error_only(junk):
    with pytest.raises(codec.CodecError):
        codec.unpackb(junk)


def test_pickle_bytes_are_just_malformed():
    import pickle  # only to build the attack payload; the codec never unpickles

    payload = pickle.dumps({"x": 1})
    with pytest.raises(codec.CodecError):
        codec.unpackb(payload)


def test_unknown_python_objects_are_refused():
    with pytest.raises(codec.CodecError, match="no pickle"):
        codec.packb({"x": object()})


def test_size_limit():
    data = codec.packb({"x": np.zeros(1000, np.uint8)})
    with pytest.raises(codec.CodecError, match="exceeds the limit"):
        codec.unpackb(data, max_bytes=100)
