"""numpy <-> tether.v1.Tensor conversion (little-endian, C order; never pickle)."""

from __future__ import annotations

import numpy as np

from tether_schemas.v1.common_pb2 import DType, Tensor

_TO_NP = {
    DType.DTYPE_FLOAT32: np.dtype("<f4"),
    DType.DTYPE_FLOAT64: np.dtype("<f8"),
    DType.DTYPE_UINT8: np.dtype("u1"),
    DType.DTYPE_INT32: np.dtype("<i4"),
    DType.DTYPE_INT64: np.dtype("<i8"),
    DType.DTYPE_BOOL: np.dtype("?"),
    DType.DTYPE_FLOAT16: np.dtype("<f2"),
}
_FROM_NP = {v.newbyteorder("<") if v.byteorder != "|" else v: k for k, v in _TO_NP.items()}


class TensorError(ValueError):
    """A Tensor message does not describe a valid array."""


def to_tensor(array: np.ndarray) -> Tensor:
    """Pack a numpy array (any byte order/layout) into a Tensor."""
    a = np.asarray(array)
    le = a.dtype.newbyteorder("<") if a.dtype.byteorder not in ("|", "=", "<") else a.dtype
    if le.byteorder == "=":
        le = le.newbyteorder("<")
    dtype = _FROM_NP.get(le)
    if dtype is None:
        raise TensorError(f"unsupported dtype {a.dtype} for a Tensor")
    data = np.ascontiguousarray(a, dtype=le)
    return Tensor(dtype=dtype, shape=list(a.shape), data=data.tobytes())


def from_tensor(t: Tensor, *, field: str = "tensor") -> np.ndarray:
    """Unpack a Tensor into a read-only numpy array; TensorError names `field` on mismatch."""
    np_dtype = _TO_NP.get(t.dtype)
    if np_dtype is None:
        raise TensorError(f"{field}: unsupported dtype {DType.Name(t.dtype) if t.dtype in DType.values() else t.dtype}")
    n = 1
    for s in t.shape:
        n *= s
    if len(t.data) != n * np_dtype.itemsize:
        raise TensorError(
            f"{field}: {len(t.data)} bytes for shape {list(t.shape)} of "
            f"{DType.Name(t.dtype)} (expected {n * np_dtype.itemsize})")
    return np.frombuffer(t.data, dtype=np_dtype).reshape(tuple(t.shape))


def expect(t: Tensor, *, field: str, dtype: int, shape: tuple[int | None, ...]) -> np.ndarray:
    """from_tensor plus a dtype and shape check (None in shape = any size)."""
    if t.dtype != dtype:
        raise TensorError(f"{field}: dtype {DType.Name(t.dtype)}, expected {DType.Name(dtype)}")
    a = from_tensor(t, field=field)
    if len(a.shape) != len(shape) or any(e is not None and e != s for e, s in zip(shape, a.shape)):
        raise TensorError(f"{field}: shape {list(a.shape)}, expected {list(shape)}")
    return a
