"""gevbev_core PointCloud <-> sensor_msgs/PointCloud2 (x, y, z, intensity as float32)."""

from __future__ import annotations

from typing import Any

import numpy as np
from sensor_msgs.msg import PointCloud2, PointField

from gevbev_core.data.types import PointCloud
from gevbev_ros.bridge.arrays import from_seq, to_seq
from gevbev_ros.bridge.geometry import header

FIELDS = ("x", "y", "z", "intensity")
_DTYPES = {
    PointField.INT8: "i1",
    PointField.UINT8: "u1",
    PointField.INT16: "i2",
    PointField.UINT16: "u2",
    PointField.INT32: "i4",
    PointField.UINT32: "u4",
    PointField.FLOAT32: "f4",
    PointField.FLOAT64: "f8",
}


class CloudFormatError(ValueError):
    """A PointCloud2 lacks a field, has inconsistent sizes or an unsupported layout."""


def float32_pointcloud2(
    data: np.ndarray, names: list[str], stamp_ns: int, frame_id: str
) -> PointCloud2:
    """Dense little-endian PointCloud2 of float32[N, K] values, field k = names[k]."""
    n, k = data.shape
    step = 4 * k
    return PointCloud2(
        header=header(stamp_ns, frame_id),
        height=1,
        width=n,
        fields=[
            PointField(name=name, offset=4 * i, datatype=PointField.FLOAT32, count=1)
            for i, name in enumerate(names)
        ],
        is_bigendian=False,
        point_step=step,
        row_step=step * n,
        data=to_seq(np.ascontiguousarray(data, np.float32).view(np.uint8).ravel(), np.uint8),
        is_dense=True,
    )


def to_pointcloud2(cloud: PointCloud, stamp_ns: int) -> PointCloud2:
    """PointCloud2 with fields x, y, z, intensity (float32, 16-byte points), frame of the cloud."""
    data = np.empty((len(cloud), 4), np.float32)
    data[:, :3] = cloud.xyz
    data[:, 3] = cloud.intensity
    return float32_pointcloud2(data, list(FIELDS), stamp_ns, cloud.frame_id)


def from_pointcloud2(msg: Any, intensity_scale: float = 0.0) -> PointCloud:
    """PointCloud of a PointCloud2 with x, y, z and (optionally) intensity of any numeric type.

    Any point layout is accepted: extra fields (ring, time, reflectivity, ...), padding inside
    a point and at the end of a row (row_step > width * point_step), organised clouds
    (height > 1). intensity_scale > 0 multiplies the intensity; 0 reads an integer intensity
    as a fraction of its type's maximum (uint8 / 255, uint16 / 65535: the model's [0, 1]) and a
    float one as it is. A missing intensity reads as 0. Raises CloudFormatError for missing
    x/y/z, big-endian data, a field that does not fit its point or too little data.
    """
    fields = {f.name: f for f in msg.fields}
    missing = [name for name in FIELDS[:3] if name not in fields]
    if missing:
        raise CloudFormatError(
            f"PointCloud2 on frame '{msg.header.frame_id}' lacks fields {missing}"
        )
    if msg.is_bigendian:
        raise CloudFormatError("big-endian PointCloud2 is not supported")
    width, height = int(msg.width), int(msg.height)
    n, step = width * height, int(msg.point_step)
    row = max(int(msg.row_step), width * step)
    raw = from_seq(msg.data, np.uint8)
    need = (height - 1) * row + width * step if n else 0
    if n and (step <= 0 or raw.size < need):
        raise CloudFormatError(
            f"PointCloud2 data has {raw.size} bytes, expected {need} "
            f"(height {height}, row_step {msg.row_step}, width {width}, point_step {step})"
        )
    if n == 0:
        return PointCloud(
            np.zeros((0, 3), np.float32), np.zeros(0, np.float32), msg.header.frame_id
        )
    names = [name for name in FIELDS if name in fields]
    for name in names:
        f = fields[name]
        if f.datatype not in _DTYPES or f.offset + np.dtype(_DTYPES[f.datatype]).itemsize > step:
            raise CloudFormatError(f"PointCloud2 field '{name}' has an unsupported layout")
    dtype = np.dtype(
        {
            "names": names,
            "formats": ["<" + _DTYPES[fields[name].datatype] for name in names],
            "offsets": [fields[name].offset for name in names],
            "itemsize": step,
        }
    )
    if row == width * step:
        packed = raw[: n * step]
    else:  # rows padded: the points of each row, row by row
        packed = np.concatenate([raw[r * row : r * row + width * step] for r in range(height)])
    rec = np.frombuffer(packed.tobytes(), dtype, count=n)
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float32)
    if "intensity" not in names:
        return PointCloud(xyz, np.zeros(n, np.float32), msg.header.frame_id)
    values = rec["intensity"]
    scale = intensity_scale
    if scale <= 0.0:
        scale = 1.0 / np.iinfo(values.dtype).max if values.dtype.kind in "iu" else 1.0
    intensity = (values.astype(np.float64) * scale).astype(np.float32)
    return PointCloud(xyz, intensity, msg.header.frame_id)
