"""Stage-two keypoints <-> PointCloud2 and CpmResponse: exact round trips, clear errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from gevbev_msgs.msg import CpmResponse
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2

from gevbev_core.cpm.keypoint_encoding import KEYPOINT_XYZ_STEP, keypoint_feature_error
from gevbev_core.cpm.select import CpmResponseData, StageTwoShare
from gevbev_core.errors import CpmDecodeError
from gevbev_core.model.heads.keypoints import Keypoints
from gevbev_ros.bridge.arrays import to_seq
from gevbev_ros.bridge.cpm import keypoints_from_msg, response_to_msg
from gevbev_ros.bridge.keypoints import keypoints_from_pointcloud2, keypoints_to_pointcloud2
from gevbev_ros.bridge.pointcloud import CloudFormatError

from .test_cpm_bridge import _answer, _request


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


def test_response_carries_compact_keypoints_within_their_bounds() -> None:
    rng = np.random.default_rng(3)
    req = _request(rng)
    resp = CpmResponseData(
        sender_id="650",
        ego_id=req.ego_id,
        request_seq=req.seq,
        stamp_ns=req.stamp_ns,
        t_map_from_sender=np.eye(4),
        u_coop=1.0,
        road=_answer(req.road_mask, rng),
        object=_answer(req.object_mask, rng),
    )
    kp = _keypoints(300)
    kp.features[:] = np.abs(kp.features)
    resp = dataclasses.replace(resp, share=StageTwoShare(np.zeros((0, 7)), np.zeros(0), kp))
    sizes = {}
    for enc in ("compact", "float32"):
        msg = response_to_msg(resp, req, "cav_650/lidar", keypoint_encoding=enc)
        sizes[enc] = len(serialize_message(msg))
        back = deserialize_message(serialize_message(msg), CpmResponse)
        xyz, feats = keypoints_from_msg(back)
        tol = (KEYPOINT_XYZ_STEP / 2 + 1e-5, keypoint_feature_error(kp) + 1e-6)
        if enc == "float32":
            tol = (0.0, 0.0)
        assert np.abs(xyz - kp.xyz).max() <= tol[0] and np.abs(feats - kp.features).max() <= tol[1]
    assert sizes["compact"] < sizes["float32"] / 2
    mixed = response_to_msg(resp, req, "x", keypoint_encoding="float32")
    mixed.keypoint_packed = to_seq(np.zeros(4, np.uint8), np.uint8)
    with pytest.raises(CpmDecodeError, match="packed payload with float32"):
        keypoints_from_msg(mixed)
