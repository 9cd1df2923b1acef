"""TfBuffer composes /tf and /tf_static along the tree; MarkerArray cubes back to boxes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from tf2_msgs.msg import TFMessage

from gevbev_core.data.types import Boxes3D
from gevbev_ros.bridge.boxes import box_markers, boxes_from_markers
from gevbev_ros.bridge.geometry import transform_stamped
from gevbev_ros.bridge.tf import TfBuffer


def _rigid(euler_deg: list[float], xyz: list[float]) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("zyx", euler_deg, degrees=True).as_matrix()
    t[:3, 3] = xyz
    return t


def test_lookup_composes_static_and_dynamic_links_at_the_stamp() -> None:
    base = [_rigid([10.0 * k, 1.0, 0.5], [k, -2.0, 0.3]) for k in range(2)]
    mount = _rigid([2.0, -1.5, 0.0], [-0.5, 0.1, 1.9])
    tf = TfBuffer()
    tf.add(
        TFMessage(transforms=[transform_stamped(mount, 0, "cav_1/base_link", "cav_1/lidar")]), True
    )
    for k, t in enumerate(base):
        tf.add(
            TFMessage(transforms=[transform_stamped(t, 100 + k, "map", "cav_1/base_link")]), False
        )
    for k, t in enumerate(base):
        got = tf.lookup("map", "cav_1/lidar", 100 + k)
        assert got is not None
        np.testing.assert_allclose(got, t @ mount, atol=1e-12)
    assert tf.lookup("map", "cav_1/lidar", 102) is None  # no base_link at that stamp
    assert tf.lookup("map", "cav_2/lidar", 100) is None
    np.testing.assert_allclose(tf.lookup("cav_1/lidar", "cav_1/lidar", 7), np.eye(4))


def test_markers_round_trip_to_boxes() -> None:
    rng = np.random.default_rng(3)
    data = np.column_stack(
        [rng.uniform(-40, 40, (5, 2)), rng.uniform(0, 2, 5), rng.uniform(1, 5, (5, 3)),
         rng.uniform(-np.pi, np.pi, 5)]
    )  # fmt: skip
    back = boxes_from_markers(box_markers(Boxes3D(data, "cav_1/lidar"), 5, "fused", (1, 0, 0, 1)))
    assert back.frame_id == "cav_1/lidar" and list(back.ids) == [0, 1, 2, 3, 4]
    np.testing.assert_allclose(back.data, data, atol=1e-9)
    empty = boxes_from_markers(box_markers(Boxes3D.empty("map"), 5, "fused", (1, 0, 0, 1)))
    assert len(empty) == 0 and empty.frame_id == "map"
    mixed = box_markers(Boxes3D(data, "map"), 5, "gt", (1, 0, 0, 1))
    mixed.markers[2].header.frame_id = "other"
    with pytest.raises(ValueError, match="several frames"):
        boxes_from_markers(mixed)
