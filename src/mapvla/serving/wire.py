"""The wire format of openpi's policy protocol: msgpack with numpy arrays.

A numpy array travels as a msgpack map ``{b"__ndarray__": True, b"data": <raw bytes>, b"dtype": <dtype.str>,
b"shape": <list of ints>}`` and a numpy scalar as ``{b"__npgeneric__": True, b"data": <item>, b"dtype": <dtype.str>}``
(byte-string keys, as ``openpi_client.msgpack_numpy`` writes them). Everything else is plain msgpack: maps, lists,
strings (str type), bytes (bin type), numbers, booleans, nil. Nothing is ever unpickled: object, void and complex
arrays are refused in both directions, and a received array must have exactly as many bytes as its dtype and shape
say. Decoded arrays are read-only views of the received message.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

from mapvla.shared.errors import InputError

__all__ = ["WireError", "packb", "unpackb", "MAX_ARRAY_DIMS"]

#: Refused dtype kinds: object (would need pickle), void (structured), complex (openpi refuses it too).
_REFUSED_KINDS = ("O", "V", "c")

#: More dimensions than any observation or action needs; bounds the work a hostile shape can ask for.
MAX_ARRAY_DIMS = 8


class WireError(InputError):
    """A message that is not valid msgpack, or whose numpy payload is inconsistent or of a refused dtype."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind in _REFUSED_KINDS:
            raise WireError(f"cannot send a numpy array of dtype {obj.dtype} (object, void and complex are refused)")
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        if obj.dtype.kind in _REFUSED_KINDS:
            raise WireError(f"cannot send a numpy scalar of dtype {obj.dtype}")
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode an object of type {type(obj).__name__}")


def _dtype(spec: Any) -> np.dtype:
    if isinstance(spec, bytes):
        spec = spec.decode("ascii", errors="replace")
    if not isinstance(spec, str):
        raise WireError(f"numpy payload has a dtype field of type {type(spec).__name__}, expected a string")
    try:
        dt = np.dtype(spec)
    except TypeError as e:
        raise WireError(f"numpy payload has an unknown dtype {spec!r}") from e
    if dt.kind in _REFUSED_KINDS:
        raise WireError(f"numpy payload of dtype {dt} is refused (object, void and complex arrays are not accepted)")
    return dt


def _decode(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        dt = _dtype(obj.get(b"dtype"))
        data, shape = obj.get(b"data"), obj.get(b"shape")
        if not isinstance(data, bytes):
            raise WireError("numpy array payload lacks its raw bytes (field 'data')")
        if not isinstance(shape, (list, tuple)) or len(shape) > MAX_ARRAY_DIMS:
            raise WireError(
                f"numpy array payload has shape {shape!r}; expected a list of at most {MAX_ARRAY_DIMS} ints"
            )
        if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
            raise WireError(f"numpy array payload has shape {shape!r}; every dimension must be an int >= 0")
        count = 1
        for n in shape:
            count *= n
        if count * dt.itemsize != len(data):
            raise WireError(
                f"numpy array payload of shape {tuple(shape)} and dtype {dt} needs {count * dt.itemsize} bytes, "
                f"the message carries {len(data)}"
            )
        return np.frombuffer(data, dtype=dt).reshape(shape)
    if b"__npgeneric__" in obj:
        dt = _dtype(obj.get(b"dtype"))
        try:
            return dt.type(obj.get(b"data"))
        except (TypeError, ValueError, OverflowError) as e:
            raise WireError(f"numpy scalar payload {obj.get(b'data')!r} is not a valid {dt}") from e
    return obj


def packb(obj: Any) -> bytes:
    """Encode ``obj`` (nested dicts/lists of numbers, strings, numpy arrays and scalars) as one message."""
    try:
        return msgpack.packb(obj, default=_encode, use_bin_type=True)
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError) as e:
        raise WireError(f"cannot encode message: {e}") from e


def unpackb(data: bytes) -> Any:
    """Decode one message; raise :class:`WireError` (never anything else) on malformed input."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"expected a binary msgpack message, got {type(data).__name__}")
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=False)
    except WireError:
        raise
    except Exception as e:  # msgpack raises several unrelated types (ExtraData, FormatError, ValueError, ...)
        raise WireError(f"malformed msgpack message ({type(e).__name__}: {e})") from e
