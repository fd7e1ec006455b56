"""msgpack with numpy arrays carried exactly (dtype, shape, raw little-endian bytes).

Decoding is bounded: msgpack's own limits cap every length field, and an array's declared shape
must match its byte count, so a hostile length cannot make the decoder allocate more than the
message's own size.

``unpack`` raises :class:`DecodeError` for what it checks (the size limit, the array header) and
for msgpack's own errors on malformed input, nothing else: any other exception is a bug, which the
fuzz tests (tests/test_messages.py) would report.
"""

from __future__ import annotations

import struct
from typing import Any

import msgpack
import numpy as np

ARRAY_EXT = 1
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
_DTYPES = {
    0: np.dtype("<f8"),
    1: np.dtype("<i8"),
    2: np.dtype("<f4"),
    3: np.dtype("<i4"),
    4: np.dtype("u1"),
    5: np.dtype("?"),
}
_CODES = {v: k for k, v in _DTYPES.items()}
_MAX_NDIM = 6


class DecodeError(ValueError):
    """A message that could not be decoded; the text says why."""


class DecoderBugError(RuntimeError):
    """An unexpected exception inside the array decoder: a bug, never a verdict on the input."""


# what msgpack raises on malformed input: FormatError, StackError, ExtraData and its limit checks are
# ValueErrors (invalid UTF-8 and, with strict_map_key, non-string keys too), OutOfData an UnpackException
_MSGPACK_ERRORS = (ValueError, msgpack.exceptions.UnpackException)


_HEADS: dict[tuple[np.dtype, tuple[int, ...]], bytes] = {}  # array header by (dtype, shape): most repeat


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        code = _CODES.get(obj.dtype)  # native little-endian dtypes compare equal to their '<' form
        if code is None:
            dt = obj.dtype.newbyteorder("<") if obj.dtype.byteorder not in ("<", "|", "=") else obj.dtype
            dt = np.dtype(dt.str.replace("=", "<"))
            if dt not in _CODES:
                raise TypeError(f"arrays of dtype {obj.dtype} are not supported on the wire")
            obj, code = obj.astype(dt), _CODES[dt]
        if obj.ndim > _MAX_NDIM:
            raise TypeError(f"arrays of more than {_MAX_NDIM} dimensions are not supported")
        key = (obj.dtype, obj.shape)
        head = _HEADS.get(key)
        if head is None:
            head = struct.pack(f"<BB{obj.ndim}I", code, obj.ndim, *obj.shape)
            if len(_HEADS) < 4096:
                _HEADS[key] = head
        return msgpack.ExtType(ARRAY_EXT, head + obj.tobytes())
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _ext_hook(code: int, data: bytes) -> Any:
    try:
        return _decode_ext(code, data)
    except DecodeError:
        raise
    except Exception as exc:  # not a ValueError, so unpack lets it through
        raise DecoderBugError(f"array decoder: {type(exc).__name__}: {exc}") from exc


def _decode_ext(code: int, data: bytes) -> Any:
    if code != ARRAY_EXT:
        raise DecodeError(f"unknown msgpack extension type {code}")
    if len(data) < 2:
        raise DecodeError("array header too short")
    dcode, ndim = data[0], data[1]
    if dcode not in _DTYPES:
        raise DecodeError(f"unknown array dtype code {dcode}")
    if ndim > _MAX_NDIM or len(data) < 2 + 4 * ndim:
        raise DecodeError("bad array header")
    shape = struct.unpack_from(f"<{ndim}I", data, 2)
    dtype = _DTYPES[dcode]
    body = memoryview(data)[2 + 4 * ndim :]
    count, extent = 1, 1
    for s in shape:
        count *= s
        extent *= max(s, 1)  # a zero-sized array beside huge axes is still no shape numpy can make
    if extent > MAX_MESSAGE_BYTES:
        raise DecodeError(f"array shape {shape} is too large")
    if count * dtype.itemsize != len(body):
        raise DecodeError(f"array shape {shape} does not match its {len(body)} bytes")
    return np.frombuffer(body, dtype=dtype).reshape(shape).copy()


def pack(obj: Any) -> bytes:
    """Encode a message (dicts, lists, scalars, strings, numpy arrays) to msgpack bytes."""
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpack(data: bytes) -> Any:
    """Decode msgpack bytes produced by :func:`pack`; raise :class:`DecodeError` on bad input."""
    if len(data) > MAX_MESSAGE_BYTES:
        raise DecodeError(f"message of {len(data)} bytes exceeds the {MAX_MESSAGE_BYTES} byte limit")
    n = len(data)
    try:
        return msgpack.unpackb(
            data,
            ext_hook=_ext_hook,
            raw=False,
            strict_map_key=True,
            max_str_len=n,
            max_bin_len=n,
            max_array_len=n,
            max_map_len=n,
            max_ext_len=n,
        )
    except (DecodeError, DecoderBugError):
        raise
    except _MSGPACK_ERRORS as exc:
        raise DecodeError(f"not valid msgpack: {type(exc).__name__}: {exc}") from None
