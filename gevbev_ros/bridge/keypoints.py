"""Stage-two keypoints <-> sensor_msgs/PointCloud2 (fields x, y, z, f0 .. f{C-1}, float32)."""

from __future__ import annotations

from typing import Any

import numpy as np
from sensor_msgs.msg import PointCloud2, PointField

from gevbev_core.model.heads.keypoints import Keypoints
from gevbev_ros.bridge.arrays import from_seq
from gevbev_ros.bridge.pointcloud import CloudFormatError, float32_pointcloud2


def keypoints_to_pointcloud2(kp: Keypoints, stamp_ns: int) -> PointCloud2:
    """A dense float32 PointCloud2 in kp.frame_id: x, y, z, then the C learned features."""
    names = ["x", "y", "z", *(f"f{i}" for i in range(kp.channels))]
    data = np.concatenate([kp.xyz, kp.features], axis=1)
    return float32_pointcloud2(data, names, stamp_ns, kp.frame_id)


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
