"""msgpack with NumPy arrays, in the wire format of openpi-client's ``msgpack_numpy``.

An ``ndarray`` travels as the map ``{b"__ndarray__": True, b"data": <raw bytes, C order>,
b"dtype": <dtype.str, e.g. "|u1", "<f4">, b"shape": [..]}`` and a NumPy scalar as
``{b"__npgeneric__": True, b"data": <item>, b"dtype": <dtype.str>}``; everything else is plain
msgpack (``str`` keys, ``bytes`` stay bytes). Object, void and complex arrays are refused, as
openpi's client refuses them (no pickle fallback). Unpacked arrays are read-only views of the
message buffer; copy before writing into them.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

_UNSUPPORTED_KINDS = ("V", "O", "c")


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in _UNSUPPORTED_KINDS:
        raise ValueError(f"msgpack_numpy: unsupported dtype {obj.dtype} (object/void/complex)")
    if isinstance(obj, np.ndarray):
        return {
            b"__ndarray__": True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"msgpack_numpy: cannot serialize {type(obj).__name__}")


def _decode(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        return np.ndarray(
            buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=tuple(obj[b"shape"])
        )
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def packb(obj: Any) -> bytes:
    """Serializes ``obj`` (nested dicts, lists, str, numbers, ndarrays, NumPy scalars)."""
    return msgpack.packb(obj, default=_encode)


def unpackb(data: bytes) -> Any:
    """Inverse of `packb` (and of openpi-client's ``msgpack_numpy.packb``)."""
    return msgpack.unpackb(data, object_hook=_decode)
