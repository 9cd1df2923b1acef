"""numpy <-> rclpy sequence fields without per-element Python loops."""

from __future__ import annotations

import array
from typing import Any

import numpy as np
from numpy.typing import NDArray

_TYPECODES = {
    np.dtype(np.float32): "f",
    np.dtype(np.float64): "d",
    np.dtype(np.uint8): "B",
    np.dtype(np.int8): "b",
    np.dtype(np.uint16): "H",
    np.dtype(np.int16): "h",
    np.dtype(np.uint32): "I",
    np.dtype(np.int32): "i",
    np.dtype(np.uint64): "Q",
    np.dtype(np.int64): "q",
}


def to_seq(values: NDArray[Any] | bytes, dtype: Any) -> array.array[Any]:
    """array.array for a ROS sequence field of element type `dtype` (one memcpy).

    rclpy stores unbounded numeric sequences as array.array; building it from bytes avoids the
    per-element checks a list or ndarray assignment costs (~65 ms per MB).
    """
    dt = np.dtype(dtype)
    data = values if isinstance(values, bytes) else np.ascontiguousarray(values, dt).tobytes()
    return array.array(_TYPECODES[dt], data)


def from_seq(values: Any, dtype: Any) -> NDArray[Any]:
    """Read-only numpy view of a ROS sequence field (array.array, bytes or list)."""
    dt = np.dtype(dtype)
    if isinstance(values, array.array | bytes | bytearray | memoryview):
        return np.frombuffer(values, dt)
    return np.asarray(values, dt)
