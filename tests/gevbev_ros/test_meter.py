"""Byte accounting of CPM responses: per-layer parts and the stage-two part."""

from __future__ import annotations

import numpy as np
from gevbev_msgs.msg import CpmResponse
from rclpy.serialization import serialize_message

from gevbev_core.model.heads.keypoints import stage_two_bytes
from gevbev_ros.bridge.arrays import to_seq
from gevbev_ros.meter import CPM_RESPONSE, STAGE_TWO, format_table, measure, summarize


def test_stage_two_bytes_are_the_proposal_and_keypoint_arrays() -> None:
    empty = CpmResponse(sender_id="650", ego_id="641", request_seq=3)
    full = CpmResponse(sender_id="650", ego_id="641", request_seq=3, keypoint_feature_dim=32)
    p, q = 5, 40
    full.proposal_centers = to_seq(np.ones(3 * p), np.float32)
    full.proposal_sizes = to_seq(np.ones(3 * p), np.float32)
    full.proposal_yaws = to_seq(np.ones(p), np.float32)
    full.proposal_scores = to_seq(np.ones(p), np.float32)
    full.keypoint_xyz = to_seq(np.ones(3 * q), np.float32)
    full.keypoint_features = to_seq(np.ones(32 * q), np.float32)
    r_empty = measure("/cav_650/cpm/response", CPM_RESPONSE, serialize_message(empty), CpmResponse)
    r_full = measure("/cav_650/cpm/response", CPM_RESPONSE, serialize_message(full), CpmResponse)
    assert r_empty.layer_bytes[STAGE_TWO] == 3 + 7 * 4 == stage_two_bytes(0)
    values = 8 * p + 35 * q
    # Every added value is 4 bytes on the wire, and the stage-two part grows by exactly that.
    assert r_full.bytes - r_empty.bytes == 4 * values
    assert r_full.layer_bytes[STAGE_TWO] - r_empty.layer_bytes[STAGE_TWO] == 4 * values
    assert r_full.layer_bytes["road"] == r_empty.layer_bytes["road"]
    assert STAGE_TWO not in r_full.paper_bytes
    assert r_full.layer_bytes[STAGE_TWO] == stage_two_bytes(p, float32_keypoints=(q, 32))
    table = format_table(summarize([r_full]))
    assert f"stage_two {r_full.layer_bytes[STAGE_TWO]:,}" in table
