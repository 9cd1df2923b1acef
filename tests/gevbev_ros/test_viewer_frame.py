"""The viewer capture assembles one frame from the viewer topics' messages and the bag's TF,
and renders it: the ground truth lands in the ego's LiDAR frame, the PNG is written."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rclpy
from PIL import Image
from rclpy.context import Context
from tf2_msgs.msg import TFMessage

from gevbev_core.data.types import Boxes3D, GridSpec, PointCloud
from gevbev_ros.bridge.boxes import box_markers
from gevbev_ros.bridge.geometry import transform_stamped
from gevbev_ros.bridge.grid import to_occupancy_grid
from gevbev_ros.bridge.pointcloud import to_pointcloud2
from gevbev_ros.viewer_frame import ViewerCapture, ViewerFrame, render_png

STAMP = 5_000_000_000


def _pose(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    t = np.eye(4)
    t[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    t[:3, 3] = [x, y, z]
    return t


def test_capture_assembles_the_frame_in_the_lidar_frame_and_renders(
    ros_env: dict[str, str], monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    for key, value in ros_env.items():
        monkeypatch.setenv(key, value)
    base, mount = _pose(120.0, -40.0, 0.7), _pose(-0.5, 0.0, 0.0, 1.9)
    t_map_lidar = base @ mount
    in_lidar = Boxes3D(np.array([[10.0, 5.0, 0.0, 4.5, 1.9, 1.5, 0.3]]), "cav_1/lidar")
    truth_map = in_lidar.transformed(t_map_lidar, "map")
    grid = GridSpec.centered(50.0, 0.4)
    conf = np.full((grid.height, grid.width), -1, np.int8)
    conf[100:150, :] = 80
    got: list[ViewerFrame] = []
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("viewer_capture_test", context=ctx)
    try:
        cap = ViewerCapture(node, "1", STAMP, got.append)
        cap._grid(to_occupancy_grid(conf, grid, "cav_1/lidar", STAMP))
        cap._markers("truth")(box_markers(truth_map, STAMP, "gt", (0, 1, 0, 1)))
        cap._markers("fused")(box_markers(in_lidar, STAMP, "fused", (1, 0, 0, 1)))
        xyz = np.random.default_rng(0).uniform(-40, 40, (500, 3)).astype(np.float32)
        cap._cloud(
            to_pointcloud2(PointCloud(xyz, np.zeros(500, np.float32), "cav_1/lidar"), STAMP)
        )
        assert not got  # no TF yet
        cap._tf(False)(
            TFMessage(transforms=[transform_stamped(base, STAMP, "map", "cav_1/base_link")])
        )
        assert not got
        static = transform_stamped(mount, 0, "cav_1/base_link", "cav_1/lidar")
        cap._tf(True)(TFMessage(transforms=[static]))
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    (frame,) = got
    np.testing.assert_allclose(frame.truth.data, in_lidar.data, atol=1e-9)
    np.testing.assert_array_equal(frame.confidence, conf)
    np.testing.assert_allclose(frame.points, xyz)
    assert frame.grid == grid and len(frame.fused) == 1
    png = render_png(frame, tmp_path / "frame.png", "test frame")
    with Image.open(png) as image:
        assert image.size == (960, 840)
