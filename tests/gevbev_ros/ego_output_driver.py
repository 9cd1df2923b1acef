"""Child process of test_ego_outputs: plays the ego's own cav_node and two cooperative CAVs
(A, B) for an ego_node, every vehicle at a pose that is not the identity, and records as exact
CDR bytes (hex, in a JSON report) what went in (the ego's map and proposals, each request, each
response) and what the ego put out on /ego/fused_map, /ego/fused_boxes, /ego/stats and the
viewer topics /ego/viewer/{road_confidence, road_uncertainty, boxes}.

Cars are placed in "map" (CARS_IN_EGO: where they lie in the ego frame) and each vehicle sees
them in its own frame: the ego car 0, A cars 0 and 1, B cars 0 and 2.

Scenario "fusion": A and B answer at once (A in COMPACT, B in float32 cell evidence).
Scenario "late": A answers at once; B answers only after the fused map of that request has
come out (so after the deadline, whatever it is); then no more maps come, and the driver waits
for the ego's /diagnostics to say ERROR after the last frame. The ego's diagnostics are
recorded in both.

Usage: ego_output_driver.py REPORT_JSON SCENARIO EGO_ID A_ID B_ID FRAMES TIMEOUT_S
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from gevbev_msgs.msg import BoxArray, CpmRequest, CpmResponse, EvidentialMap, FusionStats
from nav_msgs.msg import OccupancyGrid
from rclpy.serialization import deserialize_message, serialize_message
from visualization_msgs.msg import MarkerArray

from gevbev_core.cooperative import EgoView, RequestMode, RequestPlanner
from gevbev_core.cpm.select import CpmRequestData, StageTwoShare, make_response
from gevbev_core.data.types import Boxes3D, GridSpec
from gevbev_core.evidential.field import EvidenceField
from gevbev_ros.bridge.boxes import to_box_array
from gevbev_ros.bridge.cpm import request_from_msg, response_to_msg
from gevbev_ros.bridge.evidential import map_from_msg, map_to_msg
from gevbev_ros.bridge.geometry import ns_from_time
from gevbev_ros.bridge.msgtypes import default_qos
from gevbev_ros.bridge.wire import wire_bytes
from gevbev_ros.node_params import EgoNodeParams
from gevbev_ros.rosenv import apply_ros_environment

T0 = 1_700_000_000_000_000_000
GRID = GridSpec.centered(20.0, 0.4)
#: x, y, yaw of three cars in the ego frame
CARS_IN_EGO = np.array([[8.0, 2.0, 0.3], [-6.0, 10.0, 1.2], [5.0, -12.0, -0.4]])


def pose(x: float, y: float, yaw: float) -> np.ndarray:
    """float64[4, 4]: a planar pose."""
    t = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:3, 3] = [x, y, 0.4]
    return t


T_MAP_FROM_EGO = pose(120.0, -35.0, 0.5)
#: the cooperative CAVs, placed relative to the ego
T_MAP_FROM = {
    "A": T_MAP_FROM_EGO @ pose(10.0, 4.0, -1.1),
    "B": T_MAP_FROM_EGO @ pose(-7.0, -6.0, 2.4),
}
SEEN = {"ego": (0,), "A": (0, 1), "B": (0, 2)}
SCORES = {"ego": (0.9,), "A": (0.8, 0.7), "B": (0.6, 0.75)}


def cars_in(t_map_from_cav: np.ndarray, which: tuple[int, ...]) -> np.ndarray:
    """float64[K, 7]: cars `which` in the frame of a vehicle at t_map_from_cav."""
    t_cav_from_ego = np.linalg.inv(t_map_from_cav) @ T_MAP_FROM_EGO
    yaw_offset = np.arctan2(t_cav_from_ego[1, 0], t_cav_from_ego[0, 0])
    out = []
    for k in which:
        x, y, yaw = CARS_IN_EGO[k]
        c = t_cav_from_ego @ np.array([x, y, -1.0, 1.0])
        out.append([c[0], c[1], c[2], 4.4, 1.9, 1.6, yaw + yaw_offset])
    return np.array(out)


def field(rng: np.random.Generator, frame_id: str) -> EvidenceField:
    n = 500
    return EvidenceField(
        rng.uniform(-16, 16, (n, 2)).astype(np.float32),
        rng.uniform(0.1, 3.0, (n, 2)).astype(np.float32),
        rng.uniform(0.3, 1.2, (n, 4)).astype(np.float32),
        frame_id,
    )


def same_cells(a: CpmRequestData, b: CpmRequestData) -> bool:
    return a.seq == b.seq and all(
        np.array_equal(a.mask(layer), b.mask(layer)) for layer in ("road", "object")
    )


def main() -> None:
    out_path, scenario, ego = Path(sys.argv[1]), sys.argv[2], sys.argv[3]
    ids = {"A": sys.argv[4], "B": sys.argv[5]}
    frames, timeout = int(sys.argv[6]), float(sys.argv[7])
    apply_ros_environment()
    rclpy.init()
    node = rclpy.create_node("ego_output_driver")
    rng = np.random.default_rng(7)
    rel = default_qos("gevbev_msgs/msg/EvidentialMap", "")
    map_pub = node.create_publisher(EvidentialMap, f"/cav_{ego}/evidential_map", rel)
    props_pub = node.create_publisher(BoxArray, f"/cav_{ego}/proposals", rel)
    resp_pub = {
        k: node.create_publisher(CpmResponse, f"/cav_{c}/cpm/response", rel)
        for k, c in ids.items()
    }
    got: dict[str, list] = {
        "request": [], "fused_map": [], "fused_boxes": [], "stats": [], "confidence": [],
        "uncertainty": [], "markers": [],
    }  # fmt: skip
    arrived: dict[str, list[float]] = {"request": [], "fused_map": []}

    def record(kind: str) -> object:
        def callback(msg: object) -> None:
            got[kind].append(msg)
            if kind in arrived:
                arrived[kind].append(time.monotonic())

        return callback

    for kind, cls, topic in (
        ("request", CpmRequest, "/cpm/request"),
        ("fused_map", EvidentialMap, "/ego/fused_map"),
        ("fused_boxes", BoxArray, "/ego/fused_boxes"),
        ("stats", FusionStats, "/ego/stats"),
        ("confidence", OccupancyGrid, "/ego/viewer/road_confidence"),
        ("uncertainty", OccupancyGrid, "/ego/viewer/road_uncertainty"),
        ("markers", MarkerArray, "/ego/viewer/boxes"),
    ):
        node.create_subscription(cls, topic, record(kind), rel)
    diagnostics: list[tuple[int, str, int, int]] = []  # level, message, stamp, received (ns)

    def on_diagnostics(msg: DiagnosticArray) -> None:
        for s in msg.status:
            if s.name == f"gevbev/ego_node/{ego}":
                stamp = ns_from_time(msg.header.stamp)
                diagnostics.append((s.level[0], s.message, stamp, time.time_ns()))

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 50)

    def frame(name: str) -> str:
        return f"cav_{ids[name]}/lidar"

    fields = {name: (field(rng, frame(name)), field(rng, frame(name))) for name in ids}

    def answer(request: CpmRequestData, name: str, stamp: int) -> bytes:
        """CAV `name`'s response (A: COMPACT, B: float32 cell evidence) as wire bytes."""
        share = StageTwoShare(cars_in(T_MAP_FROM[name], SEEN[name]), np.array(SCORES[name]))
        response = make_response(
            request, *fields[name], T_MAP_FROM[name], 1.0,
            sender_id=ids[name], stamp_ns=stamp, share=share,
        )  # fmt: skip
        encoding = "compact" if name == "A" else "float32"
        return wire_bytes(response_to_msg(response, request, frame(name), encoding=encoding))

    def spin_until(cond: object, what: str) -> None:
        end = time.monotonic() + timeout
        while not cond():  # type: ignore[operator]
            if time.monotonic() > end:
                raise SystemExit(f"ego_output_driver: timed out waiting for {what}")
            rclpy.spin_once(node, timeout_sec=0.01)

    spin_until(
        lambda: all(p.get_subscription_count() for p in (map_pub, props_pub, *resp_pub.values())),
        "the ego_node's subscriptions",
    )
    # the ego's publishers, matched to our subscriptions, before the first frame
    for topic in ("/cpm/request", "/ego/fused_map", "/ego/fused_boxes", "/ego/stats",
                  "/ego/viewer/road_confidence", "/ego/viewer/boxes"):  # fmt: skip
        spin_until(lambda t=topic: node.count_publishers(t) > 0, f"a publisher of {topic}")
    sent: dict[str, list[bytes]] = {"ego_map": [], "ego_proposals": [], "A": [], "B": []}
    waited_ms: list[float] = []  # request received -> fused map received
    ego_frame = f"cav_{ego}/lidar"
    planner = RequestPlanner(ego, u_ego=EgoNodeParams().u_ego)
    for k in range(frames):
        stamp = T0 + k * 100_000_000
        own = to_box_array(
            Boxes3D(cars_in(T_MAP_FROM_EGO, SEEN["ego"]), ego_frame), stamp, SCORES["ego"]
        )
        sent["ego_proposals"].append(wire_bytes(own))
        props_pub.publish(sent["ego_proposals"][-1])
        rclpy.spin_once(node, timeout_sec=0.1)  # the proposals before the map
        road, obj = field(rng, ego_frame), field(rng, ego_frame)
        sent["ego_map"].append(
            wire_bytes(
                map_to_msg(
                    ego, stamp, t_map_from_sensor=T_MAP_FROM_EGO, grid=GRID, road=road, obj=obj
                )
            )
        )
        # The answers are made before the request comes, from the request the ego will make
        # (its planner on the ego's map): sent the moment the request arrives, they make the
        # 50 ms deadline even on a loaded machine.
        view = map_from_msg(deserialize_message(sent["ego_map"][-1], EvidentialMap))
        own_road, own_obj = view.on_grid(GRID)
        expected = planner.plan(
            EgoView(stamp, T_MAP_FROM_EGO, GRID, own_road, own_obj), RequestMode.CPM_ALL
        )
        assert expected is not None
        answers = {name: answer(expected, name, stamp) for name in ("A", "B")}
        map_pub.publish(sent["ego_map"][-1])
        spin_until(lambda n=k + 1: len(got["request"]) >= n, f"the request of frame {k}")
        request_msg = got["request"][k]
        request = request_from_msg(request_msg)
        if not same_cells(request, expected):  # not the predicted one: answered now
            answers = {name: answer(request, name, stamp) for name in ("A", "B")}
        resp_pub["A"].publish(answers["A"])
        if scenario == "fusion":
            resp_pub["B"].publish(answers["B"])
        spin_until(lambda n=k + 1: len(got["fused_map"]) >= n, f"the fused map of frame {k}")
        waited_ms.append(1000 * (arrived["fused_map"][k] - arrived["request"][k]))
        if scenario == "late":
            resp_pub["B"].publish(answers["B"])  # the map is out: too late by construction
        for name in ("A", "B"):
            sent[name].append(answers[name])
        spin_until(
            lambda s=int(request_msg.seq), t=stamp: (
                any(int(x.request_seq) == s for x in got["stats"])
                and any(ns_from_time(b.header.stamp) == t for b in got["fused_boxes"])
            ),
            f"the stats and boxes of frame {k}",
        )
    frames_done_ns = time.time_ns()
    rclpy.spin_once(node, timeout_sec=0.5)  # B's last late answer reaches the ego
    if scenario == "late":
        # an ERROR from after the last frame: an earlier one (the ego waited past its input
        # timeout for the first map on a loaded machine) would end the wait before the WARN
        # of the last late answers came
        spin_until(
            lambda: any(d[0] == 2 and d[3] > frames_done_ns for d in diagnostics),
            "an ERROR on /diagnostics after the last frame",
        )
    report: dict[str, object] = {f"sent_{k}": [b.hex() for b in v] for k, v in sent.items()}
    for kind, msgs in got.items():
        report[f"got_{kind}"] = [serialize_message(m).hex() for m in msgs]
    report["waited_ms"] = waited_ms
    report["diagnostics"] = diagnostics
    out_path.write_text(json.dumps(report))
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
