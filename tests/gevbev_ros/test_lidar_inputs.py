"""A live LiDAR topic in another driver's layout: the cav_node's map of an Ouster-like cloud
(ring, time, padding, uint16 intensity) equals its map of the same points as float32 x, y, z,
intensity; a cloud without a pose gives no map and is counted."""

from __future__ import annotations

import json
import signal
import time

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import PoseStamped
from gevbev_msgs.msg import EvidentialMap
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import PointCloud2

from gevbev_core.data.types import PointCloud
from gevbev_ros.bridge.evidential import map_from_msg
from gevbev_ros.bridge.geometry import header, ns_from_time, pose_from_matrix
from gevbev_ros.bridge.msgtypes import default_qos
from gevbev_ros.bridge.pointcloud import to_pointcloud2
from gevbev_ros.bridge.wire import wire_bytes
from gevbev_ros.topics import cav_remaps, node_arguments, vehicle_namespace

from .bridge.test_pointcloud_bridge import OUSTER, layout_cloud
from .fault_driver import T0, ring_cloud


@pytest.mark.ros
def test_ouster_layout_gives_the_same_map_and_a_missing_pose_skips(
    spawn, ros_env, monkeypatch, checkpoint
) -> None:
    for key, value in ros_env.items():
        monkeypatch.setenv(key, value)
    args = node_arguments(
        namespace=vehicle_namespace("66"),
        remaps=cav_remaps("66"),
        params={"cav_id": "66", "checkpoint": checkpoint, "threads": 1, "grid_extent": 20.0},
    )
    cav = spawn("-m", "gevbev_ros.nodes.cav_node", *args)
    frame = "cav_66/lidar"
    ring = ring_cloud(frame)
    # intensities a uint16 holds exactly: the two layouts carry the same values
    counts = np.random.default_rng(1).integers(0, 65536, len(ring))
    plain = PointCloud(ring.xyz, (counts / 65535.0).astype(np.float32), frame)
    rec = np.zeros(len(ring), OUSTER)
    for i, axis in enumerate("xyz"):
        rec[axis] = ring.xyz[:, i]
    rec["intensity"], rec["ring"], rec["t"] = counts, np.arange(len(ring)) % 12, 7
    ouster = layout_cloud(rec, 900, 16, frame)  # 12 rings of 900 points, padded rows
    stamps = [T0, T0 + 100_000_000, T0 + 200_000_000]  # float32, Ouster, no pose
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("lidar_probe", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    maps: dict[int, EvidentialMap] = {}
    try:
        rel = default_qos("gevbev_msgs/msg/EvidentialMap", "")
        cloud_pub = node.create_publisher(
            PointCloud2, "/cav_66/lidar/points", default_qos("sensor_msgs/msg/PointCloud2", "")
        )
        pose_pub = node.create_publisher(PoseStamped, "/cav_66/pose", rel)
        node.create_subscription(
            EvidentialMap,
            "/cav_66/evidential_map",
            lambda m: maps.__setitem__(ns_from_time(m.header.stamp), m),
            rel,
        )

        def spin_until(cond: object, seconds: float) -> None:
            end = time.monotonic() + seconds
            while not cond() and time.monotonic() < end:  # type: ignore[operator]
                executor.spin_once(timeout_sec=0.05)

        spin_until(
            lambda: cloud_pub.get_subscription_count() and pose_pub.get_subscription_count(), 90
        )
        pose = np.eye(4)
        pose[:3, 3] = [10.0, 5.0, 1.9]
        for stamp in stamps[:2]:
            pose_pub.publish(PoseStamped(header=header(stamp, "map"), pose=pose_from_matrix(pose)))
        executor.spin_once(timeout_sec=0.2)
        cloud_pub.publish(wire_bytes(to_pointcloud2(plain, stamps[0])))
        spin_until(lambda: stamps[0] in maps, 120)
        ouster.header = header(stamps[1], frame)
        cloud_pub.publish(wire_bytes(ouster))
        spin_until(lambda: stamps[1] in maps, 120)
        cloud_pub.publish(wire_bytes(to_pointcloud2(plain, stamps[2])))  # no pose for it
        spin_until(lambda: False, 3.0)
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    cav.send_signal(signal.SIGINT)
    out, _ = cav.communicate(timeout=60)
    assert cav.returncode == 0, out
    assert sorted(maps) == stamps[:2], out  # the cloud without a pose made no map
    a, b = map_from_msg(maps[stamps[0]]), map_from_msg(maps[stamps[1]])
    assert len(a.road.centers) > 0
    for fa, fb in ((a.road, b.road), (a.object, b.object)):
        np.testing.assert_array_equal(fa.centers, fb.centers)
        np.testing.assert_allclose(fa.evidence, fb.evidence, rtol=1e-5, atol=1e-6)
    final = json.loads(next(x for x in out.splitlines() if x.startswith("cav_node final: "))[16:])
    counters = final["counters"]
    assert counters["clouds"] == 3 and counters["pose_missing"] == 1
    assert counters.get("bad_cloud", 0) == 0 and counters.get("failed_frames", 0) == 0
    assert "no pose within 50 ms, frame skipped" in out
