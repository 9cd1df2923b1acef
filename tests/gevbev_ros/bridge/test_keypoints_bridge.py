"""Stage-two keypoints <-> PointCloud2 and CpmResponse: exact round trips, clear errors."""

from __future__ import annotations

import numpy as np
import pytest
from gevbev_msgs.msg import CpmResponse
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2

from gevbev_core.errors import CpmDecodeError
from gevbev_core.model.keypoints import Keypoints
from gevbev_ros.bridge.arrays import to_seq
from gevbev_ros.bridge.cpm import keypoints_from_msg
from gevbev_ros.bridge.keypoints import keypoints_from_pointcloud2, keypoints_to_pointcloud2
from gevbev_ros.bridge.pointcloud import CloudFormatError


def _keypoints(n: int = 50, c: int = 32) -> Keypoints:
    rng = np.random.default_rng(0)
    return Keypoints(
        rng.normal(size=(n, 3)).astype(np.float32),
        rng.normal(size=(n, c)).astype(np.float32),
        "cav_641/lidar",
    )


@pytest.mark.parametrize("n", [0, 1, 50])
def test_pointcloud2_round_trip_is_exact(n: int) -> None:
    kp = _keypoints(n)
    msg = keypoints_to_pointcloud2(kp, 123_000_000)
    back = keypoints_from_pointcloud2(deserialize_message(serialize_message(msg), PointCloud2))
    assert back.frame_id == kp.frame_id and back.channels == 32
    np.testing.assert_array_equal(back.xyz, kp.xyz)
    np.testing.assert_array_equal(back.features, kp.features)
    assert len(msg.data) == n * 35 * 4


def test_pointcloud2_bad_layouts_are_named() -> None:
    msg = keypoints_to_pointcloud2(_keypoints(5), 0)
    short = keypoints_to_pointcloud2(_keypoints(5), 0)
    short.data = to_seq(np.zeros(10, np.uint8), np.uint8)
    with pytest.raises(CloudFormatError, match="10 bytes"):
        keypoints_from_pointcloud2(short)
    renamed = keypoints_to_pointcloud2(_keypoints(5), 0)
    renamed.fields[3].name = "intensity"
    with pytest.raises(CloudFormatError, match="expected x, y, z, f0"):
        keypoints_from_pointcloud2(renamed)
    nan = _keypoints(5)
    nan.features[2, 3] = np.nan
    with pytest.raises(CloudFormatError, match="non-finite"):
        keypoints_from_pointcloud2(keypoints_to_pointcloud2(nan, 0))
    assert len(keypoints_from_pointcloud2(msg)) == 5


def test_response_keypoints_reject_non_finite_and_mismatched_arrays() -> None:
    kp = _keypoints(4, 8)
    msg = CpmResponse(keypoint_feature_dim=8)
    msg.keypoint_xyz = to_seq(kp.xyz.ravel(), np.float32)
    msg.keypoint_features = to_seq(kp.features.ravel(), np.float32)
    xyz, feats = keypoints_from_msg(msg)
    np.testing.assert_array_equal(feats, kp.features)
    msg.keypoint_feature_dim = 7
    with pytest.raises(CpmDecodeError, match="feature_dim 7"):
        keypoints_from_msg(msg)
    msg.keypoint_feature_dim = 8
    bad = kp.xyz.copy()
    bad[1, 1] = np.inf
    msg.keypoint_xyz = to_seq(bad.ravel(), np.float32)
    with pytest.raises(CpmDecodeError, match="non-finite"):
        keypoints_from_msg(msg)
    assert xyz.shape == (4, 3)
