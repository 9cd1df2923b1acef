"""Child process of test_node_faults: plays the ego's own cav_node and one cooperative CAV for
an ego_node. Three frames: the cooperative response of the first has a finite but not rigid
sender pose, the second a corrupt COMPACT keypoint payload, the third is valid. Records the
requests' stage_two flags and the ego's FusionStats.

Usage: ego_fault_driver.py REPORT_JSON EGO_ID COOP_ID TIMEOUT_S
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np
import rclpy
from gevbev_msgs.msg import BoxArray, CpmRequest, CpmResponse, EvidentialMap, FusionStats
from sensor_msgs.msg import PointCloud2

from gevbev_core.cpm.select import StageTwoShare, make_response
from gevbev_core.data.types import Boxes3D, GridSpec
from gevbev_core.evidential.field import EvidenceField
from gevbev_core.model.heads.keypoints import Keypoints
from gevbev_ros.bridge.arrays import to_seq
from gevbev_ros.bridge.boxes import to_box_array
from gevbev_ros.bridge.cpm import request_from_msg, response_to_msg
from gevbev_ros.bridge.evidential import map_to_msg
from gevbev_ros.bridge.geometry import ns_from_time
from gevbev_ros.bridge.keypoints import keypoints_to_pointcloud2
from gevbev_ros.bridge.msgtypes import default_qos
from gevbev_ros.bridge.wire import wire_bytes
from gevbev_ros.rosenv import apply_ros_environment

T0 = 1_700_000_000_000_000_000
GRID = GridSpec.centered(20.0, 0.4)
BOX = np.array([[8.0, 2.0, -1.0, 4.4, 2.0, 1.6, 0.3]])
KEYPOINTS = 200


def field(rng: np.random.Generator, frame_id: str) -> EvidenceField:
    n = 600
    return EvidenceField(
        rng.uniform(-15, 15, (n, 2)).astype(np.float32),
        rng.uniform(0, 2, (n, 2)).astype(np.float32),
        rng.uniform(0.2, 1.0, (n, 4)).astype(np.float32),
        frame_id,
    )


def keypoints(rng: np.random.Generator, frame_id: str) -> Keypoints:
    xyz = BOX[0, :3] + rng.uniform(-1.5, 1.5, (KEYPOINTS, 3)) * [1.0, 0.6, 0.4]
    feats = np.abs(rng.normal(size=(KEYPOINTS, 32)))
    return Keypoints(xyz.astype(np.float32), feats.astype(np.float32), frame_id)


def main() -> None:
    report, ego, coop, timeout = Path(sys.argv[1]), sys.argv[2], sys.argv[3], float(sys.argv[4])
    apply_ros_environment()
    rclpy.init()
    node = rclpy.create_node("ego_fault_driver")
    rng = np.random.default_rng(0)
    reliable = default_qos("gevbev_msgs/msg/EvidentialMap", "")
    ego_ns, coop_ns = f"/cav_{ego}", f"/cav_{coop}"
    map_pub = node.create_publisher(EvidentialMap, f"{ego_ns}/evidential_map", reliable)
    kp_pub = node.create_publisher(PointCloud2, f"{ego_ns}/keypoints", reliable)
    props = {
        c: node.create_publisher(BoxArray, f"/cav_{c}/proposals", reliable) for c in (ego, coop)
    }
    resp_pub = node.create_publisher(CpmResponse, f"{coop_ns}/cpm/response", reliable)
    requests: list[CpmRequest] = []
    stats: list[FusionStats] = []
    node.create_subscription(CpmRequest, "/cpm/request", requests.append, reliable)
    node.create_subscription(FusionStats, "/ego/stats", stats.append, reliable)

    def spin_until(cond: object, what: str) -> None:
        end = time.monotonic() + timeout
        while not cond():  # type: ignore[operator]
            if time.monotonic() > end:
                raise SystemExit(f"ego_fault_driver: timed out waiting for {what}")
            rclpy.spin_once(node, timeout_sec=0.05)

    spin_until(
        lambda: map_pub.get_subscription_count() and resp_pub.get_subscription_count(),
        "the ego_node's subscriptions",
    )
    spin_until(kp_pub.get_subscription_count, "the keypoint subscription")
    t_ego = np.eye(4)
    t_coop = np.eye(4)
    t_coop[:3, 3] = [3.0, -1.0, 0.0]
    for k, fault in enumerate(("bad_pose", "corrupt_keypoints", None)):
        stamp = T0 + k * 100_000_000
        ego_frame, coop_frame = f"cav_{ego}/lidar", f"cav_{coop}/lidar"
        kp_pub.publish(wire_bytes(keypoints_to_pointcloud2(keypoints(rng, ego_frame), stamp)))
        props[ego].publish(wire_bytes(to_box_array(Boxes3D(BOX.copy(), ego_frame), stamp)))
        coop_box = BOX.copy()
        coop_box[0, :3] -= t_coop[:3, 3]  # the same car in the cooperative CAV's frame
        props[coop].publish(wire_bytes(to_box_array(Boxes3D(coop_box, coop_frame), stamp)))
        rclpy.spin_once(node, timeout_sec=0.2)
        road, obj = field(rng, ego_frame), field(rng, ego_frame)
        map_pub.publish(
            wire_bytes(
                map_to_msg(ego, stamp, t_map_from_sensor=t_ego, grid=GRID, road=road, obj=obj)
            )
        )
        spin_until(
            lambda s=stamp: any(ns_from_time(r.header.stamp) == s for r in requests),
            f"the request of frame {k}",
        )
        request = next(r for r in requests if ns_from_time(r.header.stamp) == stamp)
        data = request_from_msg(request)
        kp = keypoints(rng, coop_frame).transformed(np.linalg.inv(t_coop), coop_frame)
        answer = make_response(
            data,
            field(rng, coop_frame),
            field(rng, coop_frame),
            t_coop,
            1.0,
            sender_id=coop,
            stamp_ns=stamp,
            share=StageTwoShare(coop_box, np.ones(1), kp),
        )
        msg = response_to_msg(answer, data, coop_frame, keypoint_encoding="compact")
        if fault == "corrupt_keypoints":
            msg.keypoint_packed = to_seq(rng.integers(0, 256, 500, dtype=np.uint8), np.uint8)
        elif fault == "bad_pose":  # normalises to a non-rotation: must not reach the fusion
            q = msg.sender_pose.orientation
            q.x, q.y, q.z, q.w = 1e-160, 0.0, 0.0, 0.0
        resp_pub.publish(wire_bytes(msg))
        spin_until(
            lambda s=int(request.seq): any(int(x.request_seq) == s for x in stats),
            f"the stats of frame {k}",
        )
    out = {
        "stage_two": [bool(r.stage_two) for r in requests],
        "stats": [
            {
                "seq": int(s.request_seq),
                "senders": list(s.senders),
                "keypoints_used": int(s.keypoints_used),
                "boxes_refined": int(s.boxes_refined),
                "stage_two_bytes": [int(b) for b in s.stage_two_bytes],
                "invalid": int(s.responses_invalid),
            }
            for s in stats
        ],
    }
    report.write_text(json.dumps(out))
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
