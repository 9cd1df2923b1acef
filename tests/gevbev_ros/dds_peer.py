"""Child process of test_msgs_dds: publishes or raw-subscribes every gevbev_msgs type.

Usage: dds_peer.py pub|sub REPORT_JSON [TIMEOUT_S]
pub: publishes sample(name) pre-serialized (publish(wire_bytes(msg))) on /wire/bytes/<name>
     and as a message object on /wire/obj/<name> until no subscriber is left (or timeout); reports
     len(serialize_message(msg)) and the published bytes per type.
sub: raw-subscribes every topic, reports the received bytes per type and whether the
     deserialized message equals sample(name) field by field; exits once all arrived.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message

from gevbev_ros.bridge.wire import wire_bytes
from tests.gevbev_ros.msg_samples import MSG_TYPES, fields_equal, msg_class, sample

QOS = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
KINDS = ("bytes", "obj")


def run_pub(node: rclpy.node.Node, report: Path, timeout: float) -> None:
    msgs = {name: sample(name) for name in MSG_TYPES}
    wire = {name: wire_bytes(msg) for name, msg in msgs.items()}
    pubs = {
        (kind, name): node.create_publisher(msg_class(name), f"/wire/{kind}/{name}", QOS)
        for name in MSG_TYPES
        for kind in KINDS
    }
    report.write_text(
        json.dumps(
            {
                name: {"serialized": len(serialize_message(msgs[name])), "wire": data.hex()}
                for name, data in wire.items()
            }
        )
    )
    deadline = time.monotonic() + timeout
    seen = False
    while time.monotonic() < deadline:
        counts = [pub.get_subscription_count() for pub in pubs.values()]
        if all(counts):
            seen = True
            for (kind, name), pub in pubs.items():
                pub.publish(wire[name] if kind == "bytes" else msgs[name])
        elif seen and not any(counts):
            return
        rclpy.spin_once(node, timeout_sec=0.2)
    raise SystemExit("publisher: timed out")


def run_sub(node: rclpy.node.Node, report: Path, timeout: float) -> None:
    got: dict[str, dict[str, object]] = {}

    def make_cb(kind: str, name: str):  # type: ignore[no-untyped-def]
        def cb(raw: bytes) -> None:
            key = f"{kind}/{name}"
            if key not in got:
                msg = deserialize_message(raw, msg_class(name))
                got[key] = {"wire": raw.hex(), "equal": fields_equal(msg, sample(name))}

        return cb

    subs = [
        node.create_subscription(msg_class(n), f"/wire/{k}/{n}", make_cb(k, n), QOS, raw=True)
        for n in MSG_TYPES
        for k in KINDS
    ]
    expected = len(MSG_TYPES) * len(KINDS)
    deadline = time.monotonic() + timeout
    while len(got) < expected and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
    report.write_text(json.dumps(got))
    for sub in subs:
        node.destroy_subscription(sub)
    if len(got) < expected:
        raise SystemExit(f"subscriber: got only {sorted(got)}")


def main() -> None:
    role, report = sys.argv[1], Path(sys.argv[2])
    timeout = float(sys.argv[3]) if len(sys.argv) > 3 else 30.0
    rclpy.init()
    node = rclpy.create_node(f"wire_{role}")
    try:
        (run_pub if role == "pub" else run_sub)(node, report, timeout)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
