"""Child process for the lock-step test: a node that takes `delay` s per cloud.

Usage: slow_node.py REPORT_JSON DELAY_S COUNT
Per cloud on /cav_1/lidar/points: sleeps DELAY_S (the model), then publishes a BoxArray on
/cav_1/done with the cloud's stamp; exits after COUNT clouds (or 120 s) and writes
{"stamps": [...], "backlog": max clouds waiting at once}.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import rclpy
from gevbev_msgs.msg import BoxArray
from sensor_msgs.msg import PointCloud2

from gevbev_ros.bridge.msgtypes import default_qos
from gevbev_ros.rosenv import apply_ros_environment


def main() -> None:
    report, delay, count = Path(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
    apply_ros_environment()
    rclpy.init()
    node = rclpy.create_node("slow_node")
    pub = node.create_publisher(BoxArray, "/cav_1/done", default_qos("", ""))
    waiting: list[PointCloud2] = []
    stamps: list[int] = []
    backlog = 0
    node.create_subscription(
        PointCloud2,
        "/cav_1/lidar/points",
        waiting.append,
        default_qos("sensor_msgs/msg/PointCloud2", ""),
    )
    print("listening", flush=True)
    end = time.monotonic() + 120
    while len(stamps) < count and time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
        while True:  # everything that arrived meanwhile: more than one means no pacing
            n = len(waiting)
            rclpy.spin_once(node, timeout_sec=0.0)
            if len(waiting) == n:
                break
        backlog = max(backlog, len(waiting))
        if waiting:
            cloud = waiting.pop(0)
            time.sleep(delay)
            stamps.append(cloud.header.stamp.sec * 10**9 + cloud.header.stamp.nanosec)
            pub.publish(BoxArray(header=cloud.header))
    time.sleep(0.5)
    report.write_text(json.dumps({"stamps": stamps, "backlog": backlog}))
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
