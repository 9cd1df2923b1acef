"""cpm_meter: exact bytes of every CPM (or any topic) as received raw from DDS.

Subscribes raw to every topic matching --topics (re-discovered each 0.5 s), records per message
the wire bytes, header stamp (frame), sender and per-layer bytes with the paper's 8-bytes-per-cell
count beside them; prints a live summary line and, at shutdown (SIGINT / SIGTERM / --duration /
--idle-exit), a table, and writes --csv / --json.
"""

from __future__ import annotations

import argparse
import copy
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from gevbev_ros.meter import (
    MeterRecord,
    format_table,
    matches,
    measure,
    summarize,
    write_csv,
    write_json,
)
from gevbev_ros.rosenv import apply_ros_environment
from gevbev_ros.spin import preload

DEFAULT_TOPICS = ["/cpm/request", "/cav_*/cpm/response", "/ego/stats", "/ego/evaluation"]


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="cpm_meter", description=__doc__)
    p.add_argument("--topics", nargs="+", default=DEFAULT_TOPICS, help="fnmatch patterns")
    p.add_argument("--csv", type=Path, help="per-message CSV written at shutdown")
    p.add_argument("--json", type=Path, help="summary + per-message JSON written at shutdown")
    p.add_argument("--duration", type=float, default=0.0, help="stop after S seconds (0: never)")
    p.add_argument(
        "--idle-exit", type=float, default=0.0, help="stop S seconds after the last message"
    )
    p.add_argument("--summary-period", type=float, default=5.0, help="live line period (s)")
    p.add_argument(
        "--best-effort",
        action="store_true",
        help="subscribe best-effort (matches best-effort CPM writers, which reliable readers do "
        "not); default: each type's QoS",
    )
    return p.parse_known_args(argv)[0]


class Meter:
    """Raw subscriptions on matching topics; records every message."""

    def __init__(self, node: Any, patterns: list[str], best_effort: bool = False) -> None:
        preload("gevbev_ros.bridge.cpm", "rclpy.serialization")  # measure's
        self.node = node
        self.patterns = patterns
        self.best_effort = best_effort
        self.records: list[MeterRecord] = []
        self.subscriptions: dict[str, Any] = {}
        self.classes: dict[str, Any] = {}
        self.last_message = 0.0
        self.errors = 0
        self.modes: dict[tuple[str, int], str] = {}  # (ego_id, seq) -> request mode
        node.create_timer(0.5, self.discover)
        self.discover()

    def discover(self) -> None:
        from rclpy.qos import ReliabilityPolicy

        from gevbev_ros.bridge.msgtypes import default_qos, message_class

        for topic, types in self.node.get_topic_names_and_types():
            if topic in self.subscriptions or not matches(topic, self.patterns):
                continue
            msgtype = types[0]
            try:
                cls = message_class(msgtype)
            except (ImportError, AttributeError):
                self.node.get_logger().warning(f"{topic}: type {msgtype} not installed, skipped")
                self.subscriptions[topic] = None
                continue
            self.classes[topic] = cls
            qos = copy.copy(default_qos(msgtype, topic))  # may be rclpy's shared profile
            if self.best_effort:
                qos.reliability = ReliabilityPolicy.BEST_EFFORT
            self.subscriptions[topic] = self.node.create_subscription(
                cls, topic, self._callback(topic, msgtype), qos, raw=True,
                event_callbacks=_matched_callbacks(topic),
            )  # fmt: skip
            print(f"cpm_meter: subscribed {topic}", flush=True)

    def _callback(self, topic: str, msgtype: str) -> Any:
        def cb(raw: bytes) -> None:
            self.last_message = time.monotonic()
            try:
                rec = measure(topic, msgtype, raw, self.classes[topic], self.modes)
                rec.received_s = time.time()
                self.records.append(rec)
            except Exception as exc:
                self.errors += 1
                self.node.get_logger().error(f"{topic}: cannot measure a message: {exc}")

        return cb

    def live_line(self) -> str:
        total = sum(r.bytes for r in self.records)
        return (
            f"cpm_meter: {len(self.records)} msgs on {len(self.classes)} topics, "
            f"{total / 1e3:,.1f} kB, {self.errors} errors"
        )


def _matched_callbacks(topic: str) -> Any:
    """Print 'cpm_meter: matched TOPIC (N publishers)' whenever the reader on `topic` matches
    a new writer: run_demo waits for these (a volatile message written before the match is
    not counted; a subscription alone is not a match)."""
    from rclpy.event_handler import SubscriptionEventCallbacks

    def matched(info: Any) -> None:
        if info.current_count_change > 0:
            print(f"cpm_meter: matched {topic} ({info.current_count} publishers)", flush=True)

    return SubscriptionEventCallbacks(matched=matched)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    apply_ros_environment()
    import rclpy

    from gevbev_ros.spin import until_shutdown

    rclpy.init(args=sys.argv if argv is None else None)
    node = rclpy.create_node("cpm_meter")
    meter = Meter(node, args.topics, args.best_effort)
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    print("cpm_meter: ready", flush=True)
    started = last_line = time.monotonic()
    try:
        with until_shutdown(node):
            while rclpy.ok():
                rclpy.spin_once(node, timeout_sec=0.1)
                now = time.monotonic()
                if args.duration and now - started >= args.duration:
                    break
                if (
                    args.idle_exit
                    and meter.last_message
                    and now - meter.last_message > args.idle_exit
                ):
                    break
                if now - last_line >= args.summary_period:
                    last_line = now
                    print(meter.live_line(), flush=True)
    finally:
        print(format_table(summarize(meter.records)), flush=True)
        if args.csv:
            write_csv(meter.records, args.csv)
        if args.json:
            write_json(meter.records, args.json)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
