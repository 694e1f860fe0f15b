"""The one message codec: msgpack maps, numpy arrays as a msgpack extension.

Wire format of a message: a msgpack map ``{"_type": <model name>, "schema": 1, "robot_id": ...,
<fields>}``. An array is ``ExtType(ARRAY_EXT, header + raw)`` where the header is
``u8 len(dtype) | dtype (ASCII, numpy str like "<f4") | u8 ndim | ndim x u32 little-endian`` and
raw is the C-order little-endian element bytes. Decoding views the raw bytes in place
(``np.frombuffer``, read-only), so arrays are not copied a second time.

Nothing here can execute code: no pickle, a whitelist of dtypes, size limits checked before any
array is built, and every field validated by its pydantic model. Every failure is one
:class:`DecodeError` whose message names the field.
"""

from __future__ import annotations

import struct
import threading
from typing import Any, TypeVar

import msgpack
import numpy as np
from pydantic import BaseModel, ValidationError

from common.messages import SCHEMA_VERSION, Message

__all__ = ["ARRAY_EXT", "DecodeError", "encode", "decode", "MAX_PAYLOAD"]

ARRAY_EXT = 1
MAX_PAYLOAD = 16 * 1024 * 1024  # bytes; an image request is ~100 kB
_DTYPES = {"<f4", "<f8", "|u1", "<i4", "<i8", "|b1", "<u2", "<i2"}

M = TypeVar("M", bound=Message)
_WIRE = {"wire": True}  # validation context: wire arrays must carry the declared dtype
_local = threading.local()


class DecodeError(ValueError):
    """A payload that is not a valid message of the expected type. ``field`` names the culprit."""

    def __init__(self, field: str, reason: str):
        self.field = field
        self.reason = reason
        super().__init__(f"field '{field}': {reason}" if field else reason)


# --------------------------------------------------------------------------- encode


_SHAPE = [struct.Struct(f"<{n}I") for n in range(9)]  # ndim 0..8
_HEADERS: dict[tuple[np.dtype, int], bytes] = {}  # (dtype, ndim) -> header prefix
_new_ext = tuple.__new__  # ExtType's own __new__ re-checks types in Python on every array


def _ext_array(a: np.ndarray) -> msgpack.ExtType:
    # Called for every array of every published message: keep the common path short.
    key = (a.dtype, a.ndim)
    prefix = _HEADERS.get(key)
    if prefix is None:
        if a.dtype.byteorder == ">":
            return _ext_array(a.astype(a.dtype.newbyteorder("<")))
        if a.ndim >= len(_SHAPE):
            raise ValueError(f"arrays of {a.ndim} dimensions are not supported")
        dt = a.dtype.str
        prefix = _HEADERS[key] = bytes([len(dt)]) + dt.encode() + bytes([a.ndim])
    return _new_ext(msgpack.ExtType, (ARRAY_EXT, b"".join((prefix, _SHAPE[a.ndim].pack(*a.shape), a.tobytes()))))


_SCALARS = (int, float, str, bool, type(None), bytes)


def _to_wire(v: Any) -> Any:
    if type(v) in _SCALARS:  # the common case first: this runs once per field on every publish
        return v
    if isinstance(v, np.ndarray):
        return _ext_array(v)
    if isinstance(v, BaseModel):
        return _model_dict(v)
    if isinstance(v, dict):
        return {k: _to_wire(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)) and not isinstance(v, msgpack.ExtType):
        return [_to_wire(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


_WIRE_NAMES: dict[type, list[tuple[str, str]]] = {}


def _fields(cls: type[BaseModel]) -> list[tuple[str, str]]:
    names = _WIRE_NAMES.get(cls)
    if names is None:
        names = [(n, f.alias or n) for n, f in cls.model_fields.items()]
        _WIRE_NAMES[cls] = names
    return names


def _model_dict(m: BaseModel) -> dict:
    d = m.__dict__
    return {wire: _to_wire(d[name]) for name, wire in _fields(type(m))}


def encode(msg: Message, **header: Any) -> bytes:
    """Serialize ``msg``; keyword arguments override header fields (robot_id, seq, stamp_ns)."""
    body = _model_dict(msg)
    body.update(header)
    body["_type"] = type(msg).__name__
    packer = getattr(_local, "packer", None)
    if packer is None:  # one Packer per thread: publishers may run on several threads
        packer = _local.packer = msgpack.Packer(use_bin_type=True)
    return packer.pack(body)


# --------------------------------------------------------------------------- decode


_DTYPE_CACHE: dict[bytes, np.dtype] = {}


def _ext_hook(code: int, data: bytes) -> Any:
    if code != ARRAY_EXT:
        raise DecodeError("", f"unknown msgpack extension type {code}")
    try:
        n = data[0]
        dt_raw = data[1 : 1 + n]
        ndim = data[1 + n]
        off = 2 + n
        shape = _SHAPE[ndim].unpack_from(data, off)
    except (IndexError, struct.error):
        raise DecodeError("", "malformed array header") from None
    dtype = _DTYPE_CACHE.get(dt_raw)
    if dtype is None:
        dt = dt_raw.decode("ascii", "replace")
        if dt not in _DTYPES:
            raise DecodeError("", f"array dtype {dt!r} is not allowed")
        dtype = _DTYPE_CACHE[dt_raw] = np.dtype(dt)
    off += 4 * ndim
    count = 1
    for s in shape:
        count *= s
    if count * dtype.itemsize != len(data) - off:
        raise DecodeError(
            "", f"array of shape {tuple(shape)} {dtype.str} needs {count * dtype.itemsize} bytes, has {len(data) - off}"
        )
    return np.ndarray(shape, dtype, buffer=data, offset=off)  # a read-only view, no copy


def _field_name(err: dict) -> str:
    return ".".join(str(p) for p in err.get("loc", ()) if p not in ("function-plain", "function-after")) or "<root>"


def decode(data: bytes | bytearray | memoryview, cls: type[M]) -> M:
    """Parse and validate ``data`` as a ``cls`` message, or raise :class:`DecodeError`."""
    if len(data) > MAX_PAYLOAD:
        raise DecodeError("", f"payload of {len(data)} bytes exceeds {MAX_PAYLOAD}")
    try:
        obj = msgpack.unpackb(data, raw=False, ext_hook=_ext_hook, strict_map_key=True, use_list=True)
    except DecodeError as exc:
        raise DecodeError(exc.field or "<array>", exc.reason) from None
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as exc:
        raise DecodeError("", f"not a msgpack message: {type(exc).__name__}: {exc}") from None
    if not isinstance(obj, dict):
        raise DecodeError("", f"expected a msgpack map, got {type(obj).__name__}")
    mtype = obj.pop("_type", None)
    if mtype != cls.__name__:
        raise DecodeError("_type", f"message type {mtype!r} where {cls.__name__!r} is expected")
    version = obj.get("schema")
    if version != SCHEMA_VERSION:
        raise DecodeError("schema", f"schema version {version!r}; this build speaks {SCHEMA_VERSION}")
    try:
        return cls.model_validate(obj, strict=True, context=_WIRE)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        raise DecodeError(_field_name(err), err.get("msg", "invalid")) from None
