"""Child process of test_node_faults: feeds a cav_node bad and good input, records its answers.

Usage: fault_driver.py REPORT_JSON CAV_ID TIMEOUT_S
Publishes, in order: a NaN-filled cloud, an empty cloud, a cloud without x/y/z, a valid cloud
(then waits for its map), a CPM request with an invalid grid, one whose mask claims more cells
than the grid, one for an unknown CAV, a valid request; records maps and responses received,
and the valid frame's road cells in its map and in the viewer's confidence grid.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np
import rclpy
from geometry_msgs.msg import PoseStamped
from gevbev_msgs.msg import CpmRequest, CpmResponse, EvidentialMap
from nav_msgs.msg import OccupancyGrid
from sensor_msgs.msg import PointCloud2, PointField

from gevbev_core.cpm.select import CpmRequestData, Strategy
from gevbev_core.data.types import GridSpec, PointCloud
from gevbev_ros.bridge.arrays import to_seq
from gevbev_ros.bridge.cpm import request_to_msg
from gevbev_ros.bridge.geometry import header, ns_from_time, pose_from_matrix
from gevbev_ros.bridge.msgtypes import default_qos
from gevbev_ros.bridge.pointcloud import to_pointcloud2
from gevbev_ros.bridge.wire import wire_bytes
from gevbev_ros.rosenv import apply_ros_environment

T0 = 1_700_000_000_000_000_000
GRID = GridSpec.centered(20.0, 0.4)


def ring_cloud(frame_id: str) -> PointCloud:
    """A ground ring pattern around the sensor and a box: enough structure for a map."""
    az = np.linspace(-np.pi, np.pi, 900, endpoint=False)
    rings = []
    for r in np.linspace(3, 18, 12):
        rings.append(np.stack([r * np.cos(az), r * np.sin(az), np.full_like(az, -1.9)], 1))
    xyz = np.concatenate(rings).astype(np.float32)
    return PointCloud(xyz, np.full(len(xyz), 0.3, np.float32), frame_id)


def main() -> None:
    report, cav, timeout = Path(sys.argv[1]), sys.argv[2], float(sys.argv[3])
    apply_ros_environment()
    rclpy.init()
    node = rclpy.create_node("fault_driver")
    ns = f"/cav_{cav}"
    frame = f"cav_{cav}/lidar"
    cloud_pub = node.create_publisher(
        PointCloud2, f"{ns}/lidar/points", default_qos("sensor_msgs/msg/PointCloud2", "")
    )
    reliable = default_qos("gevbev_msgs/msg/CpmRequest", "")
    pose_pub = node.create_publisher(PoseStamped, f"{ns}/pose", reliable)
    req_pub = node.create_publisher(CpmRequest, "/cpm/request", reliable)
    got: dict[str, list[int]] = {"maps": [], "responses": []}
    # Per stamp: the road cells of the map message and what the viewer grid shows.
    road_cells: dict[int, list[int]] = {}
    viewer: dict[int, dict[str, list[int]]] = {}

    def on_map(m: EvidentialMap) -> None:
        stamp = ns_from_time(m.header.stamp)
        got["maps"].append(stamp)
        road_cells[stamp] = np.asarray(m.road.cell_index, np.int64).tolist()

    def on_confidence(g: OccupancyGrid) -> None:
        v = np.asarray(g.data, np.int64)
        viewer[ns_from_time(g.header.stamp)] = {
            "observed": np.flatnonzero(v >= 0).tolist(),
            "values": sorted(set(v.tolist())),
        }

    node.create_subscription(EvidentialMap, f"{ns}/evidential_map", on_map, reliable)
    node.create_subscription(OccupancyGrid, f"{ns}/viewer/road_confidence", on_confidence, 1)
    node.create_subscription(
        CpmResponse,
        f"{ns}/cpm/response",
        lambda m: got["responses"].append(m.request_seq),
        reliable,
    )

    def spin(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)

    deadline = time.monotonic() + timeout
    while cloud_pub.get_subscription_count() == 0 or req_pub.get_subscription_count() == 0:
        if time.monotonic() > deadline:
            raise SystemExit("driver: cav_node never subscribed")
        spin(0.1)
    spin(1.0)
    good = ring_cloud(frame)
    pose = np.eye(4)
    pose[:3, 3] = [10.0, 5.0, 1.9]
    for k in range(4):
        pose_pub.publish(
            PoseStamped(header=header(T0 + k * 100_000_000, "map"), pose=pose_from_matrix(pose))
        )
    nan = PointCloud(np.full((500, 3), np.nan, np.float32), np.zeros(500, np.float32), frame)
    empty = PointCloud(np.zeros((0, 3), np.float32), np.zeros(0, np.float32), frame)
    no_xyz = to_pointcloud2(good, T0 + 200_000_000)
    no_xyz.fields = [PointField(name="intensity", offset=12, datatype=PointField.FLOAT32, count=1)]
    # Each input after the previous one was processed: the node keeps only the newest cloud.
    # NaN-filled and empty clouds still give a (fully unobserved) map; the broken one none.
    bad_inputs = [
        (wire_bytes(to_pointcloud2(nan, T0)), T0),
        (wire_bytes(to_pointcloud2(empty, T0 + 100_000_000)), T0 + 100_000_000),
        (wire_bytes(no_xyz), None),
        (wire_bytes(to_pointcloud2(good, T0 + 300_000_000)), T0 + 300_000_000),
    ]
    for data, expect in bad_inputs:
        cloud_pub.publish(data)
        if expect is None:
            spin(1.5)
        while expect is not None and expect not in got["maps"] and time.monotonic() < deadline:
            spin(0.1)
    mask = np.zeros(GRID.num_cells, bool)
    mask[: GRID.num_cells // 2] = True
    request = CpmRequestData(
        ego_id="ego",
        seq=1,
        stamp_ns=T0 + 300_000_000,
        t_map_from_ego=pose,
        grid=GRID,
        u_threshold=0.5,
        strategy=Strategy.ALL,
        road_mask=mask,
        object_mask=mask,
    )
    bad_grid = request_to_msg(request, "ego/lidar")
    bad_grid.grid.width = 0
    claims_more = request_to_msg(request, "ego/lidar")
    claims_more.seq = 2
    claims_more.road_count = GRID.num_cells + 10
    claims_more.road_mask = to_seq(np.full(GRID.num_cells // 8 + 100, 255, np.uint8), np.uint8)
    claims_more.mask_encoding = CpmRequest.MASK_PACKED
    unknown = request_to_msg(dataclasses.replace(request, recipients=("999",)), "ego/lidar")
    unknown.seq = 3
    valid = request_to_msg(request, "ego/lidar")
    valid.seq = 4
    for msg in (bad_grid, claims_more, unknown, valid):
        req_pub.publish(wire_bytes(msg))
        spin(0.3)
    while 4 not in got["responses"] and time.monotonic() < deadline:
        spin(0.1)
    spin(0.5)
    good_stamp = T0 + 300_000_000
    report.write_text(
        json.dumps(
            {
                **got,
                "good_map_road_cells": road_cells.get(good_stamp),
                "good_viewer": viewer.get(good_stamp),
            }
        )
    )
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
