"""msgpack with NumPy arrays, in the wire format of openpi-client's ``msgpack_numpy``.

An ``ndarray`` travels as the map ``{b"__ndarray__": True, b"data": <raw bytes, C order>,
b"dtype": <dtype.str, e.g. "|u1", "<f4">, b"shape": [..]}`` and a NumPy scalar as
``{b"__npgeneric__": True, b"data": <item>, b"dtype": <dtype.str>}``; everything else is plain
msgpack (``str`` keys, ``bytes`` stay bytes). Unpacked arrays are read-only views of the message
buffer; copy before writing into them.

Decoding is the server's side of an open port, so it trusts nothing the peer names (openpi's
decoder builds whatever dtype the message says, and a 0-d object array then dereferences the
peer's bytes as pointers). Accepted: the dtypes an observation can carry, `ACCEPTED_DTYPES`
(bool, signed and unsigned 8-64 bit ints, float16/32/64, either byte order); a shape of at most
`MAX_NDIM` non-negative ints with at most `MAX_ELEMENTS` elements; ``data`` exactly
``prod(shape) · itemsize`` bytes; nesting at most `MAX_DEPTH` maps/lists deep. Anything else is a
`DecodeError` naming the key path, what was expected and what came. Encoding refuses object, void
and complex arrays, as openpi's client does (no pickle fallback).
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

_UNSUPPORTED_KINDS = ("V", "O", "c")

#: Kinds and item sizes the decoder builds: bool, signed/unsigned ints, float16/32/64.
ACCEPTED_DTYPES = {"b": (1,), "i": (1, 2, 4, 8), "u": (1, 2, 4, 8), "f": (2, 4, 8)}
#: At most this many axes per array (observations have at most 3).
MAX_NDIM = 8
#: At most this many elements per array (2**27: a 4096² RGB image is 50M; the message size limit of
#: the server is the tighter bound in practice).
MAX_ELEMENTS = 2**27
#: At most this many nested maps/lists (an observation is 3 deep).
MAX_DEPTH = 32

_ACCEPTED = "bool, int8/16/32/64, uint8/16/32/64, float16/32/64"


class DecodeError(ValueError):
    """A message the decoder refuses; the text names the key path, the expected and the actual."""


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


def _name(path: str) -> str:
    return path or "message"


def _dtype(obj: dict, path: str) -> np.dtype:
    """The accepted dtype named by ``obj[b"dtype"]`` (a ``dtype.str`` such as ``"<f4"``)."""
    name = obj.get(b"dtype")
    if isinstance(name, bytes):
        name = name.decode("ascii", "replace")
    # A dtype.str is at most 4 characters ("<f8"); a longer string may be a structured spec.
    if not isinstance(name, str) or not 2 <= len(name) <= 4:
        raise DecodeError(
            f"{_name(path)}: dtype: expected a NumPy dtype string such as '<f4' ({_ACCEPTED}), "
            f"got {name!r}"
        )
    try:
        dtype = np.dtype(name)
    except (TypeError, ValueError) as error:
        raise DecodeError(
            f"{_name(path)}: dtype: {name!r} is not a NumPy dtype ({error})"
        ) from None
    if dtype.itemsize not in ACCEPTED_DTYPES.get(dtype.kind, ()) or dtype.shape or dtype.fields:
        raise DecodeError(
            f"{_name(path)}: dtype: expected one of {_ACCEPTED}, got {name!r} ({dtype})"
        )
    return dtype


def _shape(obj: dict, path: str) -> tuple[int, ...]:
    shape = obj.get(b"shape")
    if not isinstance(shape, list | tuple) or not all(
        isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape
    ):
        raise DecodeError(
            f"{_name(path)}: shape: expected a list of non-negative ints, got {shape!r:.80}"
        )
    if len(shape) > MAX_NDIM:
        raise DecodeError(
            f"{_name(path)}: shape: expected at most {MAX_NDIM} axes, got {len(shape)}"
        )
    count = math.prod(shape)  # Python ints: no overflow
    if count > MAX_ELEMENTS or max(shape, default=0) > MAX_ELEMENTS:
        raise DecodeError(
            f"{_name(path)}: shape: expected at most {MAX_ELEMENTS} elements, got {tuple(shape)}"
        )
    return tuple(shape)


def _array(obj: dict, path: str) -> np.ndarray:
    dtype = _dtype(obj, path)
    shape = _shape(obj, path)
    data = obj.get(b"data")
    if not isinstance(data, bytes):
        raise DecodeError(f"{_name(path)}: data: expected bytes, got a {type(data).__name__}")
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise DecodeError(
            f"{_name(path)}: data: expected {expected} bytes (shape {shape} × {dtype.itemsize}-byte "
            f"{dtype}), got {len(data)}"
        )
    return np.ndarray(buffer=data, dtype=dtype, shape=shape)


def _scalar(obj: dict, path: str) -> np.generic:
    dtype = _dtype(obj, path)
    data = obj.get(b"data")
    # openpi sends ``item()``: a bool, an int or a float (never a string NumPy would parse).
    allowed, wanted = {
        "b": ((bool,), "a bool"),
        "i": ((int,), "an int"),
        "u": ((int,), "an int"),
        "f": ((int, float), "an int or a float"),
    }[dtype.kind]
    if not isinstance(data, allowed) or (dtype.kind in "iuf" and isinstance(data, bool)):
        raise DecodeError(
            f"{_name(path)}: data: expected {wanted} for dtype {dtype}, got a {type(data).__name__}"
        )
    if dtype.kind in "iu" and not np.iinfo(dtype).min <= data <= np.iinfo(dtype).max:
        raise DecodeError(f"{_name(path)}: data: {data} is out of range for {dtype}")
    return dtype.type(data)


def _decode(obj: Any, path: str = "", depth: int = 0) -> Any:
    """``obj`` as plain msgpack gave it → with arrays and scalars built (checked)."""
    if depth > MAX_DEPTH:
        raise DecodeError(f"{_name(path)}: nested more than {MAX_DEPTH} maps/lists deep")
    if isinstance(obj, dict):
        if b"__ndarray__" in obj:
            return _array(obj, path)
        if b"__npgeneric__" in obj:
            return _scalar(obj, path)
        return {
            key: _decode(value, f"{path}/{_key(key)}" if path else _key(key), depth + 1)
            for key, value in obj.items()
        }
    if isinstance(obj, list):
        return [_decode(value, f"{path}[{i}]", depth + 1) for i, value in enumerate(obj)]
    return obj


def _key(key: Any) -> str:
    return key if isinstance(key, str) else repr(key)


def packb(obj: Any) -> bytes:
    """Serializes ``obj`` (nested dicts, lists, str, numbers, ndarrays, NumPy scalars)."""
    return msgpack.packb(obj, default=_encode)


def unpackb(data: bytes) -> Any:
    """Inverse of `packb` (and of openpi-client's ``msgpack_numpy.packb``).

    Raises:
      DecodeError: an array or scalar the decoder refuses (see the module docstring), or nesting
        deeper than `MAX_DEPTH`; msgpack's own errors for bytes that are not msgpack.
    """
    return _decode(msgpack.unpackb(data))
