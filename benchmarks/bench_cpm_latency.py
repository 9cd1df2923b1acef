"""CPM round trip over DDS without model inference: request -> responses -> fused map.

Starts an ego cav_node, two cooperative cav_nodes and the ego_node as separate processes on a
private DDS domain; for each frame of the sample bag the cooperative clouds are published first
and their maps awaited, then the ego's cloud: the ego's request is answered from predictions
already made, so the FusionStats latency (request published -> fused map published, measured
by the ego_node) excludes inference. Also reports each cav_node's inference time per frame.
Also reports the cooperative cav_nodes' answer time (request received -> response published,
from their final log line), the part of the round trip spent evaluating their fields.
Target: median < 20 ms.
"""

from __future__ import annotations

import json
import os
import random
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent


def main() -> int:
    sys.path.insert(0, str(REPO))
    from rosbags.rosbag2 import Reader

    from gevbev_ros.demo import node_final, start_cav_node, start_ego_node, wait_ready
    from gevbev_ros.procs import ProcessGroup
    from gevbev_ros.rosenv import apply_ros_environment, ros_environment
    from gevbev_ros.weights import DEFAULT_WEIGHTS

    bag = REPO / "bags" / "sample"
    domain = random.randint(101, 200)
    env = ros_environment(domain_id=domain)
    env["PYTHONUNBUFFERED"] = "1"
    with Reader(bag) as reader:
        conns = [c for c in reader.connections if c.topic.endswith(("/lidar/points", "/pose"))]
        frames: dict[int, dict[str, bytes]] = {}
        for conn, stamp, raw in reader.messages(connections=conns):
            frames.setdefault(stamp, {})[conn.topic] = bytes(raw)
    cavs = sorted({t.split("/")[1][4:] for f in frames.values() for t in f})
    ego, coops = cavs[0], cavs[1:]
    group = ProcessGroup(env, echo=False)
    try:
        nodes = [start_cav_node(group, c, DEFAULT_WEIGHTS) for c in cavs]
        ego_node = start_ego_node(group, ego, coops, modes=["cpm_all"], deadline_ms=1000.0)
        wait_ready([*nodes, ego_node])
        os.environ.update(env)
        apply_ros_environment()
        latencies = _drive(frames, ego, coops)
    finally:
        group.stop_all()
    finals = [node_final(node.lines) for node in nodes[1:]]
    answer_ms = [ms for final in finals for ms in final.get("answer_ms", [])]
    stages: dict[str, list[float]] = {}
    for final in finals:
        for name, values in final.get("answer_stages_ms", {}).items():
            stages.setdefault(name, []).extend(values)
    result: dict[str, object] = {
        "frames": len(latencies),
        "latency_ms_median": round(statistics.median(latencies), 2) if latencies else None,
        "latency_ms_p90": round(float(np.percentile(latencies, 90)), 2) if latencies else None,
        "latency_ms_max": round(max(latencies), 2) if latencies else None,
        "coop_answer_ms_median": round(statistics.median(answer_ms), 2) if answer_ms else None,
        **{
            f"coop_{name}_ms_median": round(statistics.median(v), 2)
            for name, v in stages.items()
            if v
        },
        "target_median_ms": 20,
    }
    print(json.dumps(result, indent=1))
    from benchmarks.record import write_record

    notes = (
        "ego + 2 cooperative cav_nodes and the ego_node as separate processes over DDS on "
        "loopback (shared-memory transport); cooperative predictions made before the ego's "
        "request, so the latency excludes inference; mode cpm_all (u_ego 0.5), COMPACT cells."
    )
    print(write_record("bench_cpm_latency", "CPM round-trip latency", [result], notes))
    return 0


def _drive(frames: dict[int, dict[str, bytes]], ego: str, coops: list[str]) -> list[float]:
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from gevbev_msgs.msg import EvidentialMap, FusionStats
    from sensor_msgs.msg import PointCloud2

    from gevbev_ros.bridge.geometry import ns_from_time
    from gevbev_ros.bridge.msgtypes import default_qos

    rclpy.init()
    node = rclpy.create_node("latency_driver")
    rel = default_qos("gevbev_msgs/msg/FusionStats", "")
    pubs = {}
    for cav in [ego, *coops]:
        pubs[f"/cav_{cav}/lidar/points"] = node.create_publisher(
            PointCloud2, f"/cav_{cav}/lidar/points", default_qos("sensor_msgs/msg/PointCloud2", "")
        )
        pubs[f"/cav_{cav}/pose"] = node.create_publisher(PoseStamped, f"/cav_{cav}/pose", rel)
    maps: set[tuple[str, int]] = set()
    stats: list[float] = []

    def on_map(m: Any) -> None:
        maps.add((m.cav_id, ns_from_time(m.header.stamp)))

    def on_stats(m: Any) -> None:
        stats.append(float(m.latency_ms))

    for cav in [ego, *coops]:
        node.create_subscription(EvidentialMap, f"/cav_{cav}/evidential_map", on_map, rel)
    node.create_subscription(FusionStats, "/ego/stats", on_stats, rel)

    def spin_until(cond: Callable[[], bool], timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if cond():
                return True
            rclpy.spin_once(node, timeout_sec=0.02)
        return False

    spin_until(lambda: all(p.get_subscription_count() > 0 for p in pubs.values()), 30)
    for stamp, msgs in sorted(frames.items()):
        for cav in [ego, *coops]:
            pubs[f"/cav_{cav}/pose"].publish(msgs[f"/cav_{cav}/pose"])
        for cav in coops:
            pubs[f"/cav_{cav}/lidar/points"].publish(msgs[f"/cav_{cav}/lidar/points"])
        spin_until(lambda s=stamp: all((c, s) in maps for c in coops), 60)  # type: ignore[misc]
        n = len(stats)
        pubs[f"/cav_{ego}/lidar/points"].publish(msgs[f"/cav_{ego}/lidar/points"])
        spin_until(lambda n=n: len(stats) > n, 60)  # type: ignore[misc]
    node.destroy_node()
    rclpy.try_shutdown()
    return stats


if __name__ == "__main__":
    raise SystemExit(main())
