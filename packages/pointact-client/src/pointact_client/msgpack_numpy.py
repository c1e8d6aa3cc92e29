"""msgpack with numpy arrays in the openpi wire encoding (no pickle, ever).

Encoding, byte-compatible with ``openpi_client.msgpack_numpy``:

- ``np.ndarray`` -> map ``{b"__ndarray__": True, b"data": <raw C-order bytes>, b"dtype": dtype.str,
  b"shape": [d0, d1, ...]}``;
- numpy scalar (``np.generic``) -> map ``{b"__npgeneric__": True, b"data": <python value>,
  b"dtype": dtype.str}``;
- everything else is plain msgpack (dict, list, str, bytes, int, float, bool, None).

Object, void (structured) and complex arrays are refused on both sides, so nothing is ever
unpickled. Decoding additionally checks every array header against :class:`DecodeLimits`
(dimensions, element count, byte size and that the buffer length matches ``shape x itemsize``)
before any array is built, so a hostile or buggy peer cannot make the receiver allocate more than
the frame it already sent.

Decoded arrays are read-only views of the received frame (zero copy), as in openpi; copy them
(``np.array(x)``) to write into them.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

# dtype kinds that travel: bool, signed/unsigned int, float, bytes and unicode strings.
_ALLOWED_KINDS = frozenset("biufSU")


class DecodeError(ValueError):
    """A frame is not valid msgpack-numpy, or an array in it breaks the :class:`DecodeLimits`."""


@dataclass(frozen=True)
class DecodeLimits:
    """Bounds on what :func:`unpackb` accepts.

    ``max_ndim``: dimensions per array; ``max_elements``: elements per array;
    ``max_array_bytes``: bytes per array. The defaults are generous for robot observations
    (a 4096 x 4096 x 3 image has 50M elements) and exist to refuse absurd headers.
    """

    max_ndim: int = 8
    max_elements: int = 64 * 1024 * 1024
    max_array_bytes: int = 512 * 1024 * 1024

    def __post_init__(self) -> None:
        for name in ("max_ndim", "max_elements", "max_array_bytes"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"DecodeLimits.{name} must be a positive int, got {value!r}")


def _check_dtype(dtype: np.dtype) -> None:
    if dtype.kind not in _ALLOWED_KINDS or dtype.fields is not None or dtype.shape != ():
        raise ValueError(
            f"dtype {dtype.str!r} (kind {dtype.kind!r}) cannot be sent: only bool, int, uint, float and "
            "fixed-width string arrays travel (object, structured and complex arrays are refused; "
            "convert them, e.g. np.asarray(x, dtype=np.float32))"
        )


def pack_array(obj: Any) -> Any:
    """msgpack ``default`` hook: numpy arrays / scalars -> openpi maps; other objects pass through."""
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype)
        return {
            b"__ndarray__": True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        _check_dtype(obj.dtype)
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(
        f"cannot msgpack an object of type {type(obj).__name__}; send numpy arrays, numbers, strings, "
        "lists and dicts"
    )


def _parse_dtype(raw: Any) -> np.dtype:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    if not isinstance(raw, str) or len(raw) > 16:
        raise DecodeError(f"array dtype must be a short numpy dtype string such as '<f4', got {raw!r}")
    try:
        dtype = np.dtype(raw)
    except TypeError as err:
        raise DecodeError(f"array dtype {raw!r} is not a numpy dtype string") from err
    try:
        _check_dtype(dtype)
    except ValueError as err:
        raise DecodeError(str(err)) from err
    return dtype


def _unpack_array(obj: dict, limits: DecodeLimits) -> Any:
    if b"__ndarray__" in obj:
        dtype = _parse_dtype(obj.get(b"dtype"))
        shape = obj.get(b"shape")
        data = obj.get(b"data")
        if not isinstance(shape, list | tuple) or not all(
            isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape
        ):
            raise DecodeError(f"array shape must be a list of non-negative ints, got {shape!r}")
        if len(shape) > limits.max_ndim:
            raise DecodeError(f"array has {len(shape)} dimensions, the limit is {limits.max_ndim}")
        if not isinstance(data, bytes):
            raise DecodeError(f"array data must be bytes, got {type(data).__name__}")
        n_elements = 1
        for d in shape:
            n_elements *= d
        if n_elements > limits.max_elements:
            raise DecodeError(f"array of shape {tuple(shape)} has {n_elements} elements, the limit is {limits.max_elements}")
        n_bytes = n_elements * dtype.itemsize
        if n_bytes > limits.max_array_bytes:
            raise DecodeError(f"array of shape {tuple(shape)} needs {n_bytes} bytes, the limit is {limits.max_array_bytes}")
        if len(data) != n_bytes:
            raise DecodeError(
                f"array of shape {tuple(shape)} and dtype {dtype.str} needs {n_bytes} data bytes, got {len(data)}"
            )
        return np.ndarray(buffer=data, dtype=dtype, shape=tuple(shape))
    if b"__npgeneric__" in obj:
        dtype = _parse_dtype(obj.get(b"dtype"))
        value = obj.get(b"data")
        if not isinstance(value, bool | int | float | str | bytes):
            raise DecodeError(f"numpy scalar data must be a number or string, got {type(value).__name__}")
        try:
            return dtype.type(value)
        except (TypeError, ValueError, OverflowError) as err:
            raise DecodeError(f"numpy scalar {value!r} does not fit dtype {dtype.str}") from err
    return obj


def packb(obj: Any) -> bytes:
    """Serialise ``obj`` (nested dicts/lists of numpy arrays, numbers, strings) to one frame."""
    return msgpack.packb(obj, default=pack_array, use_bin_type=True)


def unpackb(data: bytes, limits: DecodeLimits | None = None) -> Any:
    """Inverse of :func:`packb`; raises :class:`DecodeError` on malformed or over-limit input."""
    hook = functools.partial(_unpack_array, limits=limits or DecodeLimits())
    try:
        return msgpack.unpackb(data, object_hook=hook, raw=False)
    except DecodeError:
        raise
    except (ValueError, TypeError, msgpack.UnpackException) as err:
        raise DecodeError(f"frame is not valid msgpack: {type(err).__name__}: {err}") from err


class Packer:
    """Reusable packer (as ``openpi_client.msgpack_numpy.Packer``): ``Packer().pack(obj) -> bytes``."""

    def __init__(self) -> None:
        self._packer = msgpack.Packer(default=pack_array, use_bin_type=True)

    def pack(self, obj: Any) -> bytes:
        return self._packer.pack(obj)
