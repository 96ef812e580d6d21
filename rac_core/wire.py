"""msgpack with numpy arrays, for the remote policy protocol: no pickle, ever.

An array travels as a map ``{"__ndarray__": raw bytes, "dtype": "<f4", "shape": [...]}``; only
plain numeric and bool dtypes are accepted back, so a message can never make the receiver run
code or build arbitrary objects.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

from rac_core.errors import InvalidInput

ALLOWED_KINDS = "biuf"  # bool, signed and unsigned ints, floats
MAX_ARRAY_BYTES = 64 * 1024 * 1024  # refuse arrays larger than this (bytes)


class BadMessage(InvalidInput):
    """A wire message that is not valid msgpack, or holds an array we refuse to decode."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in ALLOWED_KINDS:
            raise BadMessage(f"cannot send arrays of dtype {obj.dtype}")
        arr = np.ascontiguousarray(obj)
        return {"__ndarray__": arr.tobytes(), "dtype": arr.dtype.str, "shape": list(arr.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _decode(obj: dict) -> Any:
    if "__ndarray__" not in obj:
        return obj
    try:
        dtype = np.dtype(obj["dtype"])
        shape = tuple(int(n) for n in obj["shape"])
    except (TypeError, ValueError, KeyError) as exc:
        raise BadMessage(f"malformed array header: {exc}") from None
    if dtype.kind not in ALLOWED_KINDS or dtype.hasobject:
        raise BadMessage(f"refusing array dtype {dtype}")
    data = obj["__ndarray__"]
    if not isinstance(data, bytes | bytearray) or len(data) > MAX_ARRAY_BYTES:
        raise BadMessage("array payload missing or too large")
    if int(np.prod(shape, dtype=np.int64)) * dtype.itemsize != len(data):
        raise BadMessage(f"array of shape {shape} and dtype {dtype} does not match {len(data)} bytes")
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def pack(obj: Any) -> bytes:
    """Serialise a message (dicts, lists, numbers, strings, bytes, numpy arrays)."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpack(data: bytes) -> Any:
    """Deserialise a message made by :func:`pack`; BadMessage on anything else."""
    if not isinstance(data, bytes | bytearray):
        raise BadMessage("expected a binary msgpack frame")
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=True)
    except BadMessage:
        raise
    except Exception as exc:  # msgpack raises several types for corrupt input
        raise BadMessage(f"not a valid msgpack message: {type(exc).__name__}: {exc}") from None
