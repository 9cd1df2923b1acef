"""Child process for bag tests: raw-subscribes topics, records what arrives, in order.

Usage: bag_listener.py REPORT_JSON TIMEOUT_S TOPIC=TYPE=COUNT [...]
Exits once every topic received COUNT messages (or at the timeout) and writes
{"received": [[topic, sha256 hex], ...]} in arrival order and "offered": {topic: [[reliability,
durability], ...]}, the QoS its publishers offer (from the graph, at the first message).
Subscribes with gevbev_ros.bridge.msgtypes.default_qos (transient local for /tf_static, maps).
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
from pathlib import Path

import rclpy

from gevbev_ros.bridge.msgtypes import default_qos, message_class
from gevbev_ros.rosenv import apply_ros_environment


def main() -> None:
    report, timeout = Path(sys.argv[1]), float(sys.argv[2])
    wanted = [spec.split("=") for spec in sys.argv[3:]]
    apply_ros_environment()
    rclpy.init()
    node = rclpy.create_node("bag_listener")
    received: list[tuple[str, str]] = []
    counts = {topic: 0 for topic, _, _ in wanted}
    offered: dict[str, list[list[str]]] = {}

    def make_cb(topic: str):  # type: ignore[no-untyped-def]
        def cb(raw: bytes) -> None:
            received.append((topic, hashlib.sha256(raw).hexdigest()))
            counts[topic] += 1
            if topic not in offered:
                offered[topic] = [
                    [info.qos_profile.reliability.name, info.qos_profile.durability.name]
                    for info in node.get_publishers_info_by_topic(topic)
                ]

        return cb

    for topic, msgtype, _ in wanted:
        qos = default_qos(msgtype, topic)
        node.create_subscription(message_class(msgtype), topic, make_cb(topic), qos, raw=True)
    print("listening", flush=True)
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            if all(counts[t] >= int(n) for t, _, n in wanted):
                break
            rclpy.spin_once(node, timeout_sec=0.05)
    finally:
        report.write_text(json.dumps({"received": received, "offered": offered}))
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
