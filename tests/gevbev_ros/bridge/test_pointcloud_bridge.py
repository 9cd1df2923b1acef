"""PointCloud2 layouts of real LiDAR drivers: extra fields (ring, time), padding inside points
and after rows, organised clouds, uint8 / uint16 intensity with a scale."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2, PointField

from gevbev_core.data.types import PointCloud
from gevbev_ros.bridge.arrays import to_seq
from gevbev_ros.bridge.geometry import header
from gevbev_ros.bridge.pointcloud import CloudFormatError, from_pointcloud2, to_pointcloud2

#: an Ouster-like point: 48 bytes, x y z, 4 pad bytes, then intensity uint16, time, ring, ...
OUSTER = np.dtype(
    {
        "names": ["x", "y", "z", "intensity", "t", "reflectivity", "ring", "ambient", "range"],
        "formats": ["<f4", "<f4", "<f4", "<u2", "<u4", "<u2", "<u2", "<u2", "<u4"],
        "offsets": [0, 4, 8, 16, 20, 24, 26, 28, 32],
        "itemsize": 48,
    }
)
_TYPES = {"f4": PointField.FLOAT32, "u2": PointField.UINT16, "u4": PointField.UINT32,
          "u1": PointField.UINT8}  # fmt: skip


def layout_cloud(rec: np.ndarray, width: int, row_pad: int, frame_id: str = "os/lidar") -> Any:
    """Organised PointCloud2 (height = len(rec) // width) of structured points rec, each row
    followed by row_pad zero bytes."""
    height = len(rec) // width
    step = rec.dtype.itemsize
    rows = rec.view(np.uint8).reshape(height, width * step)
    data = np.concatenate([rows, np.zeros((height, row_pad), np.uint8)], axis=1).ravel()
    fields = [
        PointField(name=n, offset=rec.dtype.fields[n][1], datatype=_TYPES[rec.dtype[n].str[1:]],
                   count=1)
        for n in rec.dtype.names
    ]  # fmt: skip
    return PointCloud2(
        header=header(5, frame_id), height=height, width=width, fields=fields,
        is_bigendian=False, point_step=step, row_step=width * step + row_pad,
        data=to_seq(data, np.uint8), is_dense=False,
    )  # fmt: skip


def ouster_points(n: int, rng: np.random.Generator) -> np.ndarray:
    rec = np.zeros(n, OUSTER)
    for axis in "xyz":
        rec[axis] = rng.uniform(-40, 40, n)
    rec["intensity"] = rng.integers(0, 65536, n)
    rec["t"] = np.arange(n) * 1000
    rec["ring"] = np.arange(n) % 64
    return rec


def test_ouster_layout_with_ring_time_and_row_padding() -> None:
    rec = ouster_points(2 * 64, np.random.default_rng(0))
    msg = deserialize_message(serialize_message(layout_cloud(rec, 64, 16)), PointCloud2)
    cloud = from_pointcloud2(msg)
    np.testing.assert_array_equal(cloud.xyz, np.stack([rec["x"], rec["y"], rec["z"]], 1))
    # uint16 intensity as a fraction of 65535 (the model's [0, 1]); or scaled as asked
    np.testing.assert_allclose(cloud.intensity, rec["intensity"] / 65535.0, rtol=1e-6)
    scaled = from_pointcloud2(msg, intensity_scale=0.01)
    np.testing.assert_allclose(scaled.intensity, rec["intensity"] * 0.01, rtol=1e-6)
    short = layout_cloud(rec, 64, 16)
    short.data = short.data[:-100]
    with pytest.raises(CloudFormatError, match=r"expected 6160 \(height 2, row_step 3088"):
        from_pointcloud2(short)


def test_uint8_intensity_and_float_clouds_as_before() -> None:
    livox = np.dtype({"names": ["x", "y", "z", "intensity", "tag", "line"],
                      "formats": ["<f4", "<f4", "<f4", "u1", "u1", "u1"],
                      "offsets": [0, 4, 8, 12, 13, 14], "itemsize": 16})  # fmt: skip
    rec = np.zeros(10, livox)
    rec["x"] = np.arange(10)
    rec["intensity"] = [0, 255, 51, 1, 2, 3, 4, 5, 6, 7]
    cloud = from_pointcloud2(layout_cloud(rec, 10, 0))
    np.testing.assert_allclose(cloud.intensity[:3], [0.0, 1.0, 0.2], rtol=1e-6)
    np.testing.assert_array_equal(cloud.xyz[:, 0], np.arange(10))
    plain = PointCloud(np.ones((3, 3), np.float32), np.array([0.1, 7.0, 0.5], np.float32), "f")
    back = from_pointcloud2(to_pointcloud2(plain, 1))  # float intensity: as it is
    np.testing.assert_array_equal(back.intensity, plain.intensity)
