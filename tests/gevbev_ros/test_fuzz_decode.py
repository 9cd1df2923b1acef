"""Fuzzing every message type the nodes subscribe to, through the nodes' own callbacks.

For each type: mutations of a valid serialized message (bit flips, truncation, length fields
set huge, appended bytes) and well-formed messages with absurd values (hypothesis). A message
takes the path it takes in a running node: bytes that rclpy's deserializer (the rmw
typesupport) refuses never reach a typed callback and are counted here as rmw_refused; raw
subscriptions (the CPMs) get the bytes themselves. The check: no callback raises (0 crashes)
and every message leaves a trace: a counter of the node (accepted or refused by reason), a
flag of the security gate, or an answer the ego keeps for fusion. Responses to another ego
are the one thing a node skips without a trace.
"""

from __future__ import annotations

import contextlib
import dataclasses
import struct
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message

from gevbev_core.cpm.select import CpmResponseData, LayerEvidence, StageTwoShare
from gevbev_core.trust import Gate, TrustPolicy, init_ca, issue
from gevbev_ros.bridge.cdr import walk
from gevbev_ros.bridge.cpm import request_to_msg, response_to_msg
from gevbev_ros.bridge.security import sign_to_wire
from gevbev_ros.node_params import CavNodeParams, EgoNodeParams
from tests.gevbev_ros.msg_samples import sample

EGO, COOP = "641", "650"
FUZZ = settings(
    max_examples=150,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
HUGE = (0x7FFFFFFF, 0xFFFFFFFF, 0x10000000, 0x00FFFFFF)


@dataclasses.dataclass
class Nodes:
    cav: Any
    ego: Any
    sender: Gate  # the cooperative CAV's signer, for well-formed responses
    asker: Gate  # the ego's signer, for well-formed requests
    seq: int  # an open request of the ego (CPM_all)
    response: bytes  # a valid signed response to it
    request: bytes  # a valid signed request of the ego
    outcomes: dict[str, int]


@pytest.fixture(params=["sign", "enforce"])
def nodes(request, ros_env, monkeypatch, tmp_path, checkpoint) -> Iterator[Nodes]:
    import rclpy
    from rclpy.context import Context

    from gevbev_ros.nodes.cav_node import CavNode
    from gevbev_ros.nodes.ego_node import EgoNode

    for key, value in ros_env.items():
        monkeypatch.setenv(key, value)
    mode = request.param
    store = tmp_path / "keys"
    init_ca(store)
    for vid in (EGO, COOP):
        issue(store, vid)
    ctx = Context()
    rclpy.init(context=ctx)
    n_cav = rclpy.create_node("fuzz_cav", context=ctx)
    n_ego = rclpy.create_node("fuzz_ego", context=ctx)
    trust = {"security": mode, "keys_dir": str(store), "summary_period": 3600.0}
    cav = CavNode(n_cav, CavNodeParams(cav_id=COOP, checkpoint=str(checkpoint), threads=1,
                                       **trust))  # fmt: skip
    # a second CAV that never answers keeps the requests open: the answers stay in the table
    ego = EgoNode(n_ego, EgoNodeParams(ego_id=EGO, cavs=[COOP, "659"], stage_two=False, **trust))
    # the fuzzer sends thousands of messages in seconds: no rate limit in its way
    policy = TrustPolicy(rate_hz=1e9, verify_budget_hz=1e9)
    for node, vid in ((cav, COOP), (ego, EGO)):
        node.gate = Gate.open(mode, store, vid, policy=policy)
    ego.on_map(sample("EvidentialMap"))  # opens the ego's requests
    seq = min(ego.session.table._open)
    req = ego.session.table.request(seq)
    sender, asker = Gate.open("enforce", store, COOP), Gate.open("enforce", store, EGO)
    request_bytes = sign_to_wire(request_to_msg(req, f"cav_{EGO}/lidar"), asker)
    try:
        yield Nodes(cav, ego, sender, asker, seq, valid_response(req, sender), request_bytes, {})
    finally:
        cav.close()
        ego.close()
        n_cav.destroy_node()
        n_ego.destroy_node()
        rclpy.try_shutdown(context=ctx)


def valid_response(req: Any, sender: Gate) -> bytes:
    def layer(mask: np.ndarray) -> LayerEvidence:
        cells = np.flatnonzero(mask)[:40].astype(np.uint32)
        return LayerEvidence(cells, np.full((len(cells), 2), 2.0, np.float32))

    share = StageTwoShare(np.array([[5.0, 2.0, 0.0, 4.5, 1.9, 1.6, 0.3]]), np.array([0.8]))
    data = CpmResponseData(COOP, EGO, req.seq, req.stamp_ns, req.t_map_from_ego, 1.0,
                           layer(req.road_mask), layer(req.object_mask), share)  # fmt: skip
    return sign_to_wire(response_to_msg(data, req, f"cav_{COOP}/lidar"), sender)


# ---------------------------------------------------------------- mutations of valid bytes


@st.composite
def mutated(draw: st.DrawFn, base: bytes, cls: Any) -> bytes:
    """One mutation of the valid serialized message `base` of type `cls`."""
    data = bytearray(base)
    kind = draw(st.sampled_from(["flip", "truncate", "huge", "append", "overwrite"]))
    if kind == "flip":
        for bit in draw(st.lists(st.integers(32, 8 * len(data) - 1), min_size=1, max_size=8)):
            data[bit // 8] ^= 1 << (bit % 8)
    elif kind == "truncate":
        del data[draw(st.integers(0, len(data) - 1)) :]
    elif kind == "huge":
        lengths: list[int] = []
        walk(base, cls, lengths)
        off = draw(st.sampled_from(lengths))
        struct.pack_into("<I", data, off, draw(st.sampled_from(HUGE)))
    elif kind == "append":
        data += draw(st.binary(min_size=1, max_size=64))
    else:
        off = draw(st.integers(4, len(data) - 1))
        chunk = draw(st.binary(min_size=1, max_size=16))
        data[off : off + len(chunk)] = chunk
    return bytes(data)


def traces(nodes: Nodes) -> int:
    """What the nodes have recorded so far: every counter, every gate flag, every answer
    the ego keeps for fusion."""
    n = sum(nodes.cav.counters.values.values()) + sum(nodes.ego.counters.values.values())
    n += nodes.cav.gate.flagged.total() + nodes.ego.gate.flagged.total()
    return n + sum(len(p.arrivals) for p in nodes.ego.session.table._open.values())


def feed(nodes: Nodes, raw: bytes, cls: Any, callback: Callable[..., None], *,
         raw_sub: bool = False, ours: Callable[[Any], bool] = lambda m: True) -> None:  # fmt: skip
    """Deliver `raw` as a subscription of its kind would; check the trace it leaves."""
    before = traces(nodes)
    if raw_sub:
        callback(raw, None)  # (bytes, message info); raises on a crash: the test fails
    else:
        try:
            msg = deserialize_message(raw, cls)
        except Exception:
            nodes.outcomes["rmw_refused"] = nodes.outcomes.get("rmw_refused", 0) + 1
            return
        callback(msg)
    if traces(nodes) > before:
        nodes.outcomes["traced"] = nodes.outcomes.get("traced", 0) + 1
        return
    try:
        skipped = not ours(deserialize_message(raw, cls))
    except Exception:
        skipped = False
    assert skipped, f"{cls.__name__}: {len(raw)} bytes left no trace"
    nodes.outcomes["not_ours"] = nodes.outcomes.get("not_ours", 0) + 1


def test_mutated_cpm_response_and_request(nodes: Nodes) -> None:
    from gevbev_msgs.msg import CpmRequest, CpmResponse

    # the valid messages are accepted first (then their keys are seen: replays)
    feed(nodes, nodes.response, CpmResponse, nodes.ego.on_response, raw_sub=True)
    feed(nodes, nodes.request, CpmRequest, nodes.cav.on_request, raw_sub=True)
    assert nodes.ego.counters.values.keys() >= {"maps"} and nodes.cav.counters["requests"] == 1
    enforce = nodes.ego.gate.mode.value == "enforce"

    @FUZZ
    @given(st.data())
    def run(data: st.DataObject) -> None:
        raw = data.draw(mutated(nodes.response, CpmResponse))
        feed(nodes, raw, CpmResponse, nodes.ego.on_response, raw_sub=True,
             ours=lambda m: m.ego_id == EGO)  # fmt: skip
        raw = data.draw(mutated(nodes.request, CpmRequest))
        feed(nodes, raw, CpmRequest, nodes.cav.on_request, raw_sub=True,
             ours=lambda m: m.ego_id != COOP)  # fmt: skip

    run()
    ego, cav = nodes.ego, nodes.cav
    if enforce:  # nothing mutated got past the gate: every one refused, by reason
        assert cav.counters["requests"] == 1
        assert sum(len(p.arrivals) for p in ego.session.table._open.values()) == 1
        assert ego.gate.rejected.total() >= 140 and cav.gate.rejected.total() >= 140
    else:  # sign: all admitted and decoded; both outcomes of decoding occur
        assert cav.counters["requests"] > 1 and cav.counters["bad_request"] > 0
        assert ego.gate.flagged.total() > 0
    assert nodes.outcomes.get("traced", 0) >= 280, nodes.outcomes


@pytest.mark.parametrize("nodes", ["sign"], indirect=True)  # no CPMs: the mode plays no part
@pytest.mark.parametrize(
    "kind", ["PoseStamped", "EvidentialMap", "OccupancyGrid", "BoxArray", "PointCloud2"]
)
def test_mutated_typed_messages(nodes: Nodes, kind: str) -> None:
    from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion
    from gevbev_msgs.msg import BoxArray, EvidentialMap
    from nav_msgs.msg import OccupancyGrid
    from sensor_msgs.msg import PointCloud2

    from gevbev_core.model.heads.keypoints import Keypoints
    from gevbev_ros.bridge.keypoints import keypoints_to_pointcloud2
    from gevbev_ros.bridge.pointcloud import CloudFormatError, from_pointcloud2

    cav, ego = nodes.cav, nodes.ego
    hd = OccupancyGrid()
    hd.info.resolution, hd.info.width, hd.info.height = 0.5, 40, 30
    hd.data = [0, 100] * 600
    pose = PoseStamped(pose=Pose(position=Point(x=1.0), orientation=Quaternion(w=1.0)))
    kp = Keypoints(np.ones((20, 3), np.float32), np.ones((20, 32), np.float32), "cav_641/lidar")
    cases: dict[str, tuple[Any, Any, Callable[[Any], None]]] = {
        "PoseStamped": (pose, PoseStamped, cav.on_pose),
        "EvidentialMap": (sample("EvidentialMap"), EvidentialMap, ego.on_map),
        "OccupancyGrid": (hd, OccupancyGrid, ego.on_hd_map),
        "BoxArray": (sample("BoxArray"), BoxArray, ego.on_proposals),
        "PointCloud2": (keypoints_to_pointcloud2(kp, 5), PointCloud2, ego.on_keypoints),
    }
    msg, cls, callback = cases[kind]
    base = serialize_message(msg)

    @FUZZ
    @given(mutated(base, cls))
    def run(raw: bytes) -> None:
        feed(nodes, raw, cls, callback)
        if kind == "PointCloud2":  # the cav_node's cloud decoder (on its worker thread) must
            try:  # refuse with CloudFormatError, or the frame is lost as failed_frames
                cloud = deserialize_message(raw, cls)
            except Exception:
                return
            with contextlib.suppress(CloudFormatError):
                from_pointcloud2(cloud)

    run()
    assert nodes.outcomes.get("traced", 0) > 0, nodes.outcomes


# ---------------------------------------------------------------- well-formed, absurd values

ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=32)
U32 = st.integers(0, 2**32 - 1)


def test_absurd_requests_and_responses(nodes: Nodes) -> None:
    from gevbev_msgs.msg import CpmRequest, CpmResponse

    # the valid messages first: they carry the signers' certificates (the absurd ones, signed
    # within the second, name them by digest only)
    feed(nodes, nodes.response, CpmResponse, nodes.ego.on_response, raw_sub=True)
    feed(nodes, nodes.request, CpmRequest, nodes.cav.on_request, raw_sub=True)

    @FUZZ
    @given(
        st.fixed_dictionaries(
            {
                "w": U32,
                "h": U32,
                "res": ANY_FLOAT,
                "u": ANY_FLOAT,
                "strategy": st.integers(0, 255),
                "enc": st.integers(0, 255),
                "count": U32,
                "mask": st.binary(max_size=300),
                "x": ANY_FLOAT,
                "qw": ANY_FLOAT,
                "cells": st.lists(U32, max_size=30),
                "ev": st.lists(ANY_FLOAT, max_size=60),
                "props": st.lists(ANY_FLOAT, max_size=40),
                "dim": st.integers(0, 65535),
                "kenc": st.integers(0, 255),
                "packed": st.binary(max_size=200),
                "seq": st.sampled_from([nodes.seq, 0, 2**32 - 1]),
                "rseq": U32,
            }
        )
    )
    def run(v: dict[str, Any]) -> None:
        r = deserialize_message(nodes.request, CpmRequest)
        r.grid.width, r.grid.height, r.grid.resolution = v["w"], v["h"], v["res"]
        r.u_threshold, r.strategy, r.mask_encoding = v["u"], v["strategy"], v["enc"]
        r.road_count, r.road_mask = v["count"], v["mask"]
        r.ego_pose.position.x, r.ego_pose.orientation.w = v["x"], v["qw"]
        r.seq = v["rseq"]  # a fresh key mostly: not refused as a replay
        feed(nodes, sign_to_wire(r, nodes.asker), CpmRequest, nodes.cav.on_request,
             raw_sub=True)  # fmt: skip
        m = deserialize_message(nodes.response, CpmResponse)
        m.request_seq = v["seq"]
        m.sender_pose.position.x, m.sender_pose.orientation.w = v["x"], v["qw"]
        m.u_coop = v["u"]
        m.object.encoding = v["enc"] % 3
        m.object.num_cells, m.object.cell_index = len(v["cells"]), v["cells"]
        m.object.evidence = v["ev"]
        m.proposal_centers = m.proposal_sizes = v["props"]
        m.proposal_yaws = m.proposal_scores = v["props"][: len(v["props"]) // 3]
        m.keypoint_feature_dim, m.keypoint_encoding = v["dim"], v["kenc"]
        m.keypoint_packed = v["packed"]
        feed(nodes, sign_to_wire(m, nodes.sender), CpmResponse, nodes.ego.on_response,
             raw_sub=True)  # fmt: skip

    run()
    assert nodes.outcomes.get("traced", 0) >= 300, nodes.outcomes
    assert nodes.cav.counters["bad_request"] > 0


@pytest.mark.parametrize("nodes", ["sign"], indirect=True)
def test_ten_million_point_cloud_is_refused_before_it_is_queued(nodes: Nodes) -> None:
    from gevbev_ros.bridge.pointcloud import float32_pointcloud2

    points = np.zeros((10_000_000, 4), np.float32)  # x, y, z, intensity: 160 MB
    msg = float32_pointcloud2(points, ["x", "y", "z", "intensity"], 5, f"cav_{COOP}/lidar")
    del points
    nodes.cav.on_cloud(msg)
    assert nodes.cav.counters["cloud_too_large"] == 1 and not nodes.cav.worker.waiting
    small = float32_pointcloud2(np.zeros((100, 4), np.float32), ["x", "y", "z", "intensity"],
                                6, f"cav_{COOP}/lidar")  # fmt: skip
    nodes.cav.on_cloud(small)  # a real-sized cloud right after is taken
    assert nodes.cav.counters["clouds"] == 2 and nodes.cav.counters["cloud_too_large"] == 1
