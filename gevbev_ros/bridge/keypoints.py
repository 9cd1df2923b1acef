"""Stage-two keypoints <-> sensor_msgs/PointCloud2 (fields x, y, z, f0 .. f{C-1}, float32)."""

from __future__ import annotations

from typing import Any

import numpy as np
from sensor_msgs.msg import PointCloud2, PointField

from gevbev_core.model.keypoints import Keypoints
from gevbev_ros.bridge.arrays import from_seq, to_seq
from gevbev_ros.bridge.geometry import header
from gevbev_ros.bridge.pointcloud import CloudFormatError


def keypoints_to_pointcloud2(kp: Keypoints, stamp_ns: int) -> PointCloud2:
    """A dense float32 PointCloud2 in kp.frame_id: x, y, z, then the C learned features."""
    n, c = len(kp), kp.channels
    data = np.concatenate([kp.xyz, kp.features], axis=1).astype(np.float32)
    names = ["x", "y", "z", *(f"f{i}" for i in range(c))]
    step = 4 * len(names)
    return PointCloud2(
        header=header(stamp_ns, kp.frame_id),
        height=1,
        width=n,
        fields=[
            PointField(name=name, offset=4 * k, datatype=PointField.FLOAT32, count=1)
            for k, name in enumerate(names)
        ],
        is_bigendian=False,
        point_step=step,
        row_step=step * n,
        data=to_seq(np.ascontiguousarray(data).view(np.uint8).ravel(), np.uint8),
        is_dense=True,
    )


def keypoints_from_pointcloud2(msg: Any) -> Keypoints:
    """Keypoints of a PointCloud2 written by keypoints_to_pointcloud2; CloudFormatError when
    the layout differs (fields, sizes) or values are not finite."""
    where = f"keypoint PointCloud2 on frame '{msg.header.frame_id}'"
    names = [f.name for f in msg.fields]
    c = len(names) - 3
    expected = ["x", "y", "z", *(f"f{i}" for i in range(c))]
    if c < 0 or names != expected:
        raise CloudFormatError(f"{where}: fields {names[:6]}..., expected x, y, z, f0, f1, ...")
    if any(
        f.datatype != PointField.FLOAT32 or f.offset != 4 * k for k, f in enumerate(msg.fields)
    ):
        raise CloudFormatError(f"{where}: every field must be float32, packed in order")
    n = int(msg.width) * int(msg.height)
    step = 4 * len(names)
    raw = from_seq(msg.data, np.uint8)
    if msg.is_bigendian or int(msg.point_step) != step or raw.size != n * step:
        raise CloudFormatError(
            f"{where}: {raw.size} bytes, point_step {msg.point_step}; expected little-endian "
            f"{n} x {step} bytes"
        )
    data = np.frombuffer(raw.tobytes(), "<f4").reshape(n, 3 + c)
    if not np.isfinite(data).all():
        raise CloudFormatError(f"{where}: non-finite values")
    return Keypoints(data[:, :3].copy(), data[:, 3:].copy(), msg.header.frame_id)
