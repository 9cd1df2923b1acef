"""The ego's user-facing outputs over real DDS: /ego/fused_map and /ego/fused_boxes equal the
core fusion (cpm.fusion.fuse) and late box fusion (cooperative.fuse_boxes) of what was sent,
with every vehicle at a pose that is not the identity; at the default 50 ms deadline a CAV
that answers late is counted and the map goes out near the deadline without it, and
/diagnostics says WARN, then ERROR when the ego's own map stops."""

from __future__ import annotations

import ast
import json
import re
import signal
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from gevbev_msgs.msg import BoxArray, CpmRequest, CpmResponse, EvidentialMap, FusionStats
from nav_msgs.msg import OccupancyGrid
from rclpy.serialization import deserialize_message, serialize_message
from visualization_msgs.msg import Marker, MarkerArray

from gevbev_core.cooperative import fuse_boxes
from gevbev_core.cpm.fusion import FusionResult, GridEvidence, fuse
from gevbev_core.cpm.select import StageTwoShare
from gevbev_ros.bridge.boxes import from_box_array
from gevbev_ros.bridge.cpm import request_from_msg, response_from_msg
from gevbev_ros.bridge.evidential import map_from_msg
from gevbev_ros.bridge.geometry import ns_from_time
from gevbev_ros.node_params import EgoNodeParams
from gevbev_ros.topics import ego_remaps, node_arguments, vehicle_namespace

from .ego_output_driver import CARS_IN_EGO, GRID, T_MAP_FROM_EGO

DRIVER = str(Path(__file__).with_name("ego_output_driver.py"))
EGO, A, B = "77", "88", "99"


def _run(spawn: Any, tmp_path: Path, scenario: str, frames: int, **params: object) -> tuple:
    """(the driver's report, decoded; the ego_node's counters at exit, its output)."""
    args = node_arguments(
        namespace=vehicle_namespace(EGO),
        remaps=ego_remaps(EGO, [A, B], ["cpm_all"]),
        params={
            "ego_id": EGO, "cavs": [A, B], "modes": ["cpm_all"], "stage_two": False,
            "grid_extent": 20.0, **params,
        },
    )  # fmt: skip
    ego = spawn("-m", "gevbev_ros.nodes.ego_node", *args)
    report = tmp_path / f"{scenario}.json"
    driver = spawn(DRIVER, str(report), scenario, EGO, A, B, str(frames), "150")
    drv_out, _ = driver.communicate(timeout=240)
    assert driver.returncode == 0, drv_out
    ego.send_signal(signal.SIGINT)
    out, _ = ego.communicate(timeout=60)
    assert ego.returncode == 0, out
    raw = json.loads(report.read_text())
    types = {
        "sent_ego_map": EvidentialMap, "sent_ego_proposals": BoxArray, "sent_A": CpmResponse,
        "sent_B": CpmResponse, "got_request": CpmRequest, "got_fused_map": EvidentialMap,
        "got_fused_boxes": BoxArray, "got_stats": FusionStats, "got_confidence": OccupancyGrid,
        "got_uncertainty": OccupancyGrid, "got_markers": MarkerArray,
    }  # fmt: skip
    got = {
        k: [deserialize_message(bytes.fromhex(h), cls) for h in raw[k]] for k, cls in types.items()
    }
    got["waited_ms"], got["diagnostics"] = raw["waited_ms"], raw["diagnostics"]
    counters = ast.literal_eval(re.findall(r"counters (\{.*\})", out)[-1])
    assert len(got["got_fused_map"]) == frames and len(got["got_stats"]) == frames
    return got, counters, out


def _reference(got: dict, k: int, senders: list[str]) -> tuple[FusionResult, Any, list]:
    """The core's fused layers and late-fused boxes of frame k from what was sent, fusing the
    answers of `senders`; and those decoded responses."""
    request = request_from_msg(got["got_request"][k])
    own_map = map_from_msg(got["sent_ego_map"][k])
    road, obj = GridEvidence.from_sources([own_map.road, own_map.object], GRID)
    responses = [
        r
        for r in (response_from_msg(got[f"sent_{n}"][k], request) for n in ("A", "B"))
        if r.sender_id in senders
    ]
    fused = fuse(request, road, obj, responses)
    assert fused.stats.used == len(senders)
    props, scores = from_box_array(got["sent_ego_proposals"][k])
    shares = [(StageTwoShare(props.data, scores.astype(np.float64)), np.eye(4))]
    t_ego_from_map = np.linalg.inv(request.t_map_from_ego)
    shares += [(r.share, t_ego_from_map @ r.t_map_from_sender) for r in responses]
    boxes = fuse_boxes(shares, props.frame_id, None, ego=EgoNodeParams().ego_box())
    return fused, boxes, responses


def _assert_map_is(msg: Any, fused: FusionResult, stamp_ns: int) -> None:
    out = map_from_msg(msg)
    assert out.stamp_ns == stamp_ns and out.frame_id == f"cav_{EGO}/lidar"
    np.testing.assert_allclose(out.t_map_from_sensor, T_MAP_FROM_EGO, atol=1e-9)
    assert out.rasters is not None and out.grid == GRID
    for got, want in zip(out.rasters, (fused.road, fused.object), strict=True):
        np.testing.assert_array_equal(got.observed, want.observed)
        # the ego's raster and from_sources: two float32 rasterizations of the same fields
        np.testing.assert_allclose(got.evidence, want.evidence, rtol=1e-5, atol=1e-5)


@pytest.mark.ros
# One rerun: the ego's own proposals and its map come on two topics, and the executor may take
# the map first; with answers arriving at once the boxes were fused once without the ego's own
# share (a score 0.8 for 0.9; 1 of 5 full suites on 2026-12-22). Since 21a50a2 late box fusion
# waits up to 100 ms for them (gevbev_ros.ego_fusion.OWN_SHARE_WAIT_S); the rerun covers an
# executor slower than that.
@pytest.mark.flaky(reruns=1, reruns_delay=5)
def test_fused_map_and_boxes_equal_the_core_fusion(spawn, tmp_path) -> None:
    got, counters, _ = _run(spawn, tmp_path, "fusion", 2, deadline_ms=5000.0)
    for k in range(2):
        stamp = 1_700_000_000_000_000_000 + k * 100_000_000
        fused, boxes, responses = _reference(got, k, [A, B])
        # the answers carry evidence the ego lacked: the fused map is not the ego's own
        assert all(len(r.road) > 0 and len(r.object) > 0 for r in responses)
        own = map_from_msg(got["sent_ego_map"][k]).on_grid(GRID)
        assert fused.road.observed.sum() > own[0].observed.sum()
        _assert_map_is(got["got_fused_map"][k], fused, stamp)
        out_boxes, out_scores = from_box_array(got["got_fused_boxes"][k])
        assert out_boxes.frame_id == f"cav_{EGO}/lidar"
        np.testing.assert_allclose(out_boxes.data, boxes.boxes, atol=1e-4)
        np.testing.assert_allclose(out_scores, boxes.scores, atol=1e-6)
        # independently of the core: the three cars, each seen by one to three vehicles in
        # its own frame, come out once each where they lie in the ego frame
        assert len(out_boxes) == 3
        for x, y, yaw in CARS_IN_EGO:
            d = np.hypot(out_boxes.data[:, 0] - x, out_boxes.data[:, 1] - y)
            i = int(np.argmin(d))
            assert d[i] < 1e-3 and abs(np.sin(out_boxes.data[i, 6] - yaw)) < 1e-3
        # the viewer twins: the fused road layer in percent (-1 unobserved), one cube per box
        road = fused.road
        for grid, values in zip(
            (got["got_confidence"][k], got["got_uncertainty"][k]), (road.p[:, 0], road.u),
            strict=True,
        ):  # fmt: skip
            assert ns_from_time(grid.header.stamp) == stamp
            assert (grid.info.width, grid.info.height) == (GRID.width, GRID.height)
            want = np.where(road.observed, np.round(100 * values.astype(np.float64)), -1)
            np.testing.assert_allclose(np.asarray(grid.data, np.float64), want, atol=1)
        cubes = [m for m in got["got_markers"][k].markers if m.type == Marker.CUBE]
        assert sorted(
            (round(m.pose.position.x, 3), round(m.pose.position.y, 3)) for m in cubes
        ) == sorted((round(b[0], 3), round(b[1], 3)) for b in out_boxes.data)
        stats = got["got_stats"][k]
        assert sorted(stats.senders) == [A, B] and list(stats.missing) == []
        assert stats.responses_late == 0 and stats.responses_invalid == 0
    assert counters["responses_fused"] == 4 and counters.get("responses_late", 0) == 0


@pytest.mark.ros
def test_default_deadline_drops_a_late_cav_and_counts_it(spawn, tmp_path) -> None:
    assert EgoNodeParams().deadline_ms == 50.0  # the default, not set below
    frames = 3
    got, counters, out = _run(
        spawn, tmp_path, "late", frames, summary_period=0.5, input_timeout=2.0
    )
    fused_a = 0
    for k in range(frames):
        stats = got["got_stats"][k]
        assert B not in stats.senders and B in stats.missing  # B answered after the map
        senders = list(stats.senders)  # A, unless the loaded machine made it late as well
        fused_a += senders == [A]
        fused, _, _ = _reference(got, k, senders)
        _assert_map_is(got["got_fused_map"][k], fused, 1_700_000_000_000_000_000 + k * 10**8)
        # out after the deadline (B never answered in time), and near it
        assert 50.0 <= stats.latency_ms < 50.0 + 450.0, stats.latency_ms
    assert fused_a >= 1, [s.latency_ms for s in got["got_stats"]]  # A made it in time once
    # B's answers, each after its request closed, and A's when it missed the deadline
    assert counters["responses_late"] == frames + (frames - fused_a)
    assert "ms after its request" in out
    # /diagnostics: WARN naming the late and missing answers, then ERROR once the maps stop,
    # each stamped with the node's clock
    diags = got["diagnostics"]
    warned = [m for level, m, _, _ in diags if level == 1]
    assert any("responses_late +" in m and "responses_missing +" in m for m in warned), diags
    errors = [m for level, m, _, _ in diags if level == 2]
    assert errors and all("no evidential_map for " in m for m in errors), diags
    assert all(abs(received - stamp) < 10e9 for _, _, stamp, received in diags)


@pytest.mark.ros
def test_adaptive_budget_starts_from_the_link_rate_and_learns_from_the_answers(
    spawn, tmp_path
) -> None:
    # 60 kbit/s over 5 s, two CAVs: each may send its half of what a third of the rate
    # carries in half of 60 % of the window (BudgetEstimator.for_link): 1,875 bytes
    got, counters, _ = _run(
        spawn, tmp_path, "fusion", 2, deadline_ms=5000.0, adaptive_budget=True,
        link_rate_mbit=0.06,
    )  # fmt: skip
    budgets = [int(r.byte_budget) for r in got["got_request"]]
    sent = [len(serialize_message(m)) for m in got["sent_A"][:1] + got["sent_B"][:1]]
    # both answered at once, in far less than the window: the budget grows by the step (1.5x;
    # the answers, which ignore it, were larger than it)
    assert min(sent) > 1875 and budgets == [1875, 2812], (budgets, sent)
    assert counters.get("budget_held", 0) == 0
    assert [int(s.byte_budget) for s in got["got_stats"]] == budgets
