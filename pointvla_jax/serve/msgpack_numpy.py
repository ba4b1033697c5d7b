"""msgpack with numpy arrays, in the wire format of openpi's websocket policy protocol.

    payload = packb({"state": np.zeros(14, np.float32), "prompt": "fold"})
    message = unpackb(payload)          # arrays come back as read-only views of the payload

An ndarray travels as the map {b"__ndarray__": True, b"data": raw bytes (C order), b"dtype":
dtype.str such as "<f4", b"shape": [dims]}; a numpy scalar as {b"__npgeneric__": True, b"data":
its Python value, b"dtype": dtype.str}. Object, void (structured) and complex dtypes are refused
on both sides: they do not round-trip through raw bytes safely. Anything else is plain msgpack
(str, bytes, int, float, bool, None, list, dict).

Decoding checks what a peer sends (an unknown or refused dtype, a negative dimension, a byte
count that does not match the shape) and raises `ValueError` naming the problem, so a server
can answer a malformed request instead of crashing on it.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np

NDARRAY_TAG = b"__ndarray__"
SCALAR_TAG = b"__npgeneric__"
# numpy dtype kinds refused on the wire: object (O), void/structured (V), complex (c).
REFUSED_KINDS = frozenset("OVc")


class CodecError(ValueError):
    """A message that is not valid msgpack-numpy (the text names what is wrong)."""


def _check_dtype(dtype: np.dtype) -> np.dtype:
    if dtype.kind in REFUSED_KINDS:
        raise CodecError(f"dtype {dtype} (kind {dtype.kind!r}) cannot travel in msgpack-numpy: object, "
                         f"structured and complex arrays are refused; send real numbers, booleans or strings")
    return dtype


def _encode(obj):
    """msgpack `default` hook: numpy arrays and scalars → tagged maps."""
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype)
        return {NDARRAY_TAG: True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        _check_dtype(obj.dtype)
        return {SCALAR_TAG: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot pack an object of type {type(obj).__name__} in msgpack-numpy (convert it to a numpy "
                    f"array, a number, a string, a list or a dict)")


def _wire_dtype(value) -> np.dtype:
    if isinstance(value, bytes):
        value = value.decode("ascii", "replace")
    if not isinstance(value, str):
        raise CodecError(f"msgpack-numpy: dtype must be a string like '<f4', got {type(value).__name__}")
    try:
        dtype = np.dtype(value)
    except TypeError as error:
        raise CodecError(f"msgpack-numpy: unknown dtype {value!r}") from error
    return _check_dtype(dtype)


def _decode(obj: dict):
    """msgpack `object_hook`: tagged maps → read-only numpy arrays / scalars; other maps unchanged."""
    if NDARRAY_TAG in obj:
        dtype = _wire_dtype(obj.get(b"dtype"))
        shape, data = obj.get(b"shape"), obj.get(b"data")
        if not isinstance(shape, (list, tuple)) or not all(isinstance(d, int) and d >= 0 for d in shape):
            raise CodecError(f"msgpack-numpy: shape must be a list of non-negative integers, got {shape!r}")
        if not isinstance(data, bytes):
            raise CodecError(f"msgpack-numpy: array data must be bytes, got {type(data).__name__}")
        expected = math.prod(shape) * dtype.itemsize
        if len(data) != expected:
            raise CodecError(f"msgpack-numpy: array of shape {list(shape)} and dtype {dtype.str} needs {expected} "
                             f"bytes, got {len(data)}")
        # A view of the payload (no copy); bytes are immutable, so numpy marks it read-only.
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if SCALAR_TAG in obj:
        dtype = _wire_dtype(obj.get(b"dtype"))
        try:
            return dtype.type(obj.get(b"data"))
        except (TypeError, ValueError, OverflowError) as error:
            raise CodecError(f"msgpack-numpy: bad scalar of dtype {dtype.str}: {error}") from error
    return obj


def packb(obj) -> bytes:
    """Serialises `obj` (nested dicts/lists of numpy arrays, scalars and plain values) to bytes."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(payload: bytes):
    """Deserialises bytes from `packb` (or openpi's msgpack_numpy); ValueError on anything malformed."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise CodecError(f"msgpack-numpy: expected a binary message, got {type(payload).__name__}")
    try:
        return msgpack.unpackb(payload, object_hook=_decode, raw=False)
    except CodecError:
        raise
    except Exception as error:  # msgpack's ExtraData, FormatError, StackError, UnpackValueError, ...
        raise CodecError(f"the message is not valid msgpack ({type(error).__name__}: {error})") from error
