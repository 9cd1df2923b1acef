"""CPM and evidential-map messages <-> core data: exact round trips, clear errors on bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message

from gevbev_core.cpm.fusion import GridEvidence, fuse
from gevbev_core.cpm.select import (
    CpmRequestData,
    CpmResponseData,
    LayerEvidence,
    StageTwoShare,
    Strategy,
)
from gevbev_core.data.types import GridSpec
from gevbev_core.errors import CpmDecodeError
from gevbev_core.evidential.field import EvidenceField
from gevbev_core.model.heads.keypoints import Keypoints
from gevbev_ros.bridge.arrays import to_seq
from gevbev_ros.bridge.cpm import (
    keypoints_from_msg,
    proposals_from_msg,
    request_from_msg,
    request_to_msg,
    response_from_msg,
    response_to_msg,
)
from gevbev_ros.bridge.evidential import fused_map_to_msg, map_from_msg, map_to_msg

GRID = GridSpec.centered(10.0, 0.4)  # 50 x 50


def _pose(x: float, y: float, yaw: float) -> np.ndarray:
    t = np.eye(4)
    t[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    t[:3, 3] = [x, y, 1.9]
    return t


def _request(rng: np.random.Generator) -> CpmRequestData:
    return CpmRequestData(
        ego_id="641",
        seq=7,
        stamp_ns=1_629_310_890_100_000_000,
        t_map_from_ego=_pose(100.0, -50.0, 0.3),
        grid=GRID,
        u_threshold=0.5,
        strategy=Strategy.ROAD,
        road_mask=rng.random(GRID.num_cells) < 0.3,
        object_mask=rng.random(GRID.num_cells) < 0.1,
        deadline_ns=1_629_310_890_150_000_000,
    )


def _answer(mask: np.ndarray, rng: np.random.Generator) -> LayerEvidence:
    cells = np.flatnonzero(mask & (rng.random(mask.size) < 0.5)).astype(np.uint32)
    return LayerEvidence(cells, rng.uniform(0, 30, (cells.size, 2)).astype(np.float32))


def _roundtrip(msg):  # through real CDR bytes
    return deserialize_message(serialize_message(msg), type(msg))


def test_request_round_trip_is_exact() -> None:
    req = dataclasses.replace(
        _request(np.random.default_rng(0)), stage_two=True, recipients=("650", "659")
    )
    back = request_from_msg(_roundtrip(request_to_msg(req, "cav_641/lidar")))
    fields = ("ego_id", "seq", "stamp_ns", "grid", "strategy", "deadline_ns")
    for name in (*fields, "stage_two", "recipients"):
        assert getattr(back, name) == getattr(req, name), name
    assert back.u_threshold == pytest.approx(0.5)
    np.testing.assert_allclose(back.t_map_from_ego, req.t_map_from_ego, atol=1e-9)
    np.testing.assert_array_equal(back.road_mask, req.road_mask)
    np.testing.assert_array_equal(back.object_mask, req.object_mask)


@pytest.mark.parametrize("encoding", ["float32", "compact"])
def test_response_round_trip(encoding: str) -> None:
    rng = np.random.default_rng(1)
    req = _request(rng)
    resp = CpmResponseData(
        sender_id="650",
        ego_id="641",
        request_seq=7,
        stamp_ns=req.stamp_ns,
        t_map_from_sender=_pose(120.0, -45.0, 1.2),
        u_coop=1.0,
        road=_answer(req.road_mask, rng),
        object=_answer(req.object_mask, rng),
    )
    boxes = rng.normal(0, 10, (5, 7))
    kp = Keypoints(
        rng.normal(0, 10, (40, 3)).astype(np.float32),
        rng.normal(0, 1, (40, 32)).astype(np.float32),
        "cav_650/lidar",
    )
    resp = dataclasses.replace(resp, share=StageTwoShare(boxes, np.ones(5), kp))
    msg = _roundtrip(
        response_to_msg(resp, req, "cav_650/lidar", encoding=encoding, keypoint_encoding="float32")
    )
    back = response_from_msg(msg, req)
    for layer in ("road", "object"):
        np.testing.assert_array_equal(back.layer(layer).cells, resp.layer(layer).cells)
        got, want = back.layer(layer).evidence, resp.layer(layer).evidence
        if encoding == "float32":
            np.testing.assert_array_equal(got, want)
        else:  # compact: log-quantised, 2.77 % relative bound
            np.testing.assert_allclose(got, want, rtol=0.028, atol=1e-4)
    got_boxes, scores = proposals_from_msg(msg)
    np.testing.assert_allclose(got_boxes, boxes, atol=1e-5)
    np.testing.assert_array_equal(scores, np.ones(5, np.float32))
    xyz, feats = keypoints_from_msg(msg)
    np.testing.assert_array_equal(xyz, kp.xyz)
    np.testing.assert_array_equal(feats, kp.features)
    # the decoded response carries the same share: proposals and keypoints, sender frame
    assert back.share is not None and back.share.problems == ()
    np.testing.assert_allclose(back.share.boxes, boxes, atol=1e-5)
    assert back.share.keypoints is not None and back.share.keypoints.frame_id == "cav_650/lidar"
    np.testing.assert_array_equal(back.share.keypoints.features, kp.features)


def test_a_broken_share_part_is_named_and_the_evidence_still_decodes() -> None:
    rng = np.random.default_rng(4)
    req = _request(rng)
    kp = Keypoints(np.zeros((10, 3), np.float32), np.ones((10, 32), np.float32), "c")
    resp = CpmResponseData(
        "650", "641", 7, 0, _pose(0, 0, 0), 1.0, _answer(req.road_mask, rng), LayerEvidence(),
        share=StageTwoShare(np.zeros((1, 7)), np.ones(1), kp),
    )  # fmt: skip
    msg = response_to_msg(resp, req, "cav_650/lidar")  # COMPACT keypoints
    msg.keypoint_packed = to_seq(rng.integers(0, 256, 50, dtype=np.uint8), np.uint8)
    back = response_from_msg(msg, req)
    assert back.share is not None and back.share.keypoints is None
    assert len(back.share.problems) == 1 and back.share.problems[0].startswith("keypoints: ")
    np.testing.assert_array_equal(back.road.cells, resp.road.cells)
    wrong_width = response_from_msg(response_to_msg(resp, req, "c"), req, keypoint_channels=16)
    assert wrong_width.share is not None and "feature_dim 32" in wrong_width.share.problems[0]


def test_bad_messages_fail_with_the_field_named() -> None:
    rng = np.random.default_rng(2)
    req = _request(rng)
    msg = request_to_msg(req, "cav_641/lidar")
    msg.road_count += 1
    with pytest.raises(CpmDecodeError, match="road_count"):
        request_from_msg(msg)
    msg = request_to_msg(req, "cav_641/lidar")
    msg.grid.width = 0
    with pytest.raises(CpmDecodeError, match="grid"):
        request_from_msg(msg)
    msg = request_to_msg(req, "cav_641/lidar")
    msg.ego_pose.orientation.z = msg.ego_pose.orientation.w = 0.0  # zero quaternion
    with pytest.raises(CpmDecodeError, match="ego_pose"):
        request_from_msg(msg)
    resp = CpmResponseData(
        "650", "641", 7, 0, _pose(0, 0, 0), 1.0, _answer(req.road_mask, rng), LayerEvidence()
    )
    good = response_to_msg(resp, req, "cav_650/lidar", encoding="float32")
    empty = response_from_msg(good, req).share  # no share sent: none on the wire either
    assert empty is not None and len(empty.boxes) == 0 and empty.keypoints is None
    unrequested = np.flatnonzero(~req.road_mask)[:1].astype(np.uint32)
    good.road.cell_index = to_seq(unrequested, np.uint32)
    good.road.evidence = to_seq(np.ones(2), np.float32)
    good.road.num_cells = 1
    with pytest.raises(CpmDecodeError, match="not requested"):
        response_from_msg(good, req)
    other = response_to_msg(resp, req, "cav_650/lidar")
    other.request_seq = 8
    with pytest.raises(CpmDecodeError, match="not the request"):
        response_from_msg(other, req)
    nan = response_to_msg(resp, req, "cav_650/lidar", encoding="float32")
    nan.road.evidence = to_seq(np.full(2 * resp.road.cells.size, np.nan), np.float32)
    with pytest.raises(CpmDecodeError):
        response_from_msg(nan, req)


def test_evidential_map_round_trip() -> None:
    rng = np.random.default_rng(3)
    n = 300
    road = EvidenceField(
        rng.uniform(-9, 9, (n, 2)).astype(np.float32),
        rng.uniform(0, 9, (n, 2)).astype(np.float32),
        rng.uniform(0.2, 1.0, (n, 4)).astype(np.float32),
        "cav_641/lidar",
    )
    obj = EvidenceField(road.centers[:50], road.evidence[:50], None, "cav_641/lidar")
    t = _pose(3.0, 4.0, 0.5)
    msg = _roundtrip(map_to_msg("641", 123, t_map_from_sensor=t, grid=GRID, road=road, obj=obj))
    back = map_from_msg(msg)
    assert back.cav_id == "641" and back.stamp_ns == 123 and back.grid == GRID
    np.testing.assert_allclose(back.t_map_from_sensor, t, atol=1e-9)
    q = rng.uniform(-10, 10, (500, 2))
    np.testing.assert_array_equal(back.road.draw(q), road.draw(q))
    np.testing.assert_array_equal(back.object.draw(q), obj.draw(q))
    assert back.object.sigmas is None
    cells, ev = road.rasterize(GRID)
    assert list(msg.road.cell_index) == cells.tolist()
    np.testing.assert_array_equal(np.asarray(msg.road.cell_evidence).reshape(-1, 2), ev)


def test_the_map_raster_is_the_ego_evidence_and_the_fused_map_round_trips() -> None:
    rng = np.random.default_rng(5)
    road = EvidenceField(
        rng.uniform(-9, 9, (200, 2)).astype(np.float32),
        rng.uniform(0, 9, (200, 2)).astype(np.float32),
        rng.uniform(0.2, 1.0, (200, 4)).astype(np.float32),
        "cav_641/lidar",
    )
    obj = EvidenceField(road.centers[:40], road.evidence[:40], road.sigmas[:40], road.frame_id)
    t = _pose(3.0, 4.0, 0.5)
    data = map_from_msg(map_to_msg("641", 9, t_map_from_sensor=t, grid=GRID, road=road, obj=obj))
    assert data.rasters is not None
    drawn = GridEvidence.from_sources([road, obj], GRID)
    for got, want in zip(data.on_grid(GRID), drawn, strict=True):
        np.testing.assert_array_equal(got.observed, want.observed)
        np.testing.assert_allclose(got.evidence, want.evidence, rtol=1e-4, atol=1e-5)
    no_cells = map_from_msg(
        map_to_msg("641", 9, t_map_from_sensor=t, grid=GRID, road=road, obj=obj, with_cells=False)
    )
    assert no_cells.rasters is None  # drawn from the fields instead
    np.testing.assert_array_equal(no_cells.on_grid(GRID)[0].observed, drawn[0].observed)
    req = _request(rng)
    answer = CpmResponseData(
        "650", "641", 7, 0, _pose(0, 0, 0), 1.0, _answer(req.road_mask, rng),
        _answer(req.object_mask, rng),
    )  # fmt: skip
    result = fuse(req, drawn[0], drawn[1], [answer])
    msg = _roundtrip(
        fused_map_to_msg(
            result,
            stamp_ns=9,
            frame_id="cav_641/lidar",
            t_map_from_ego=t,
            grid=GRID,
            nu=(2.0, 2.0),
        )
    )
    back = map_from_msg(msg)
    assert back.cav_id == "fused" and back.rasters is not None
    for got, want in zip(back.rasters, (result.road, result.object), strict=True):
        np.testing.assert_array_equal(got.observed, want.observed)
        np.testing.assert_array_equal(got.evidence, want.evidence)
