"""bag_play: replay a rosbag2 directory over DDS (the recorded CDR bytes), like `ros2 bag play`.

Recorded CDR is published as is, padded to the 4-byte multiple that DDS carries between
processes anyway (gevbev_ros.bridge.wire), so subscribers receive exactly the published bytes.
Each topic is offered with the QoS profile recorded in the bag (offered_qos_profiles, as
`ros2 bag play` does: transient local /tf_static and /gt/road reach late-joining viewers), a
--qos override, or, for bags without one, gevbev_ros.bridge.msgtypes.default_qos.
With --lockstep the nodes pace the replay: the messages of one frame (one header stamp) go out,
then bag_play waits until each named output topic carried its messages stamped with that frame
before it publishes the next frame, so a slow machine drops no cloud and gets the same figures.
With --step-stdin an orchestrator steps the frames and reads the player's events from stdout:
'frame done STAMP' and 'matched TOPIC' (a publisher or a lock-step subscription of the player
matched a new peer: after restarting a node, the next frame waits until it is matched, or its
best-effort cloud would be lost). It exits when its stdin closes, not after its last frame.
"""

from __future__ import annotations

import argparse
import queue
import sys
import threading
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from gevbev_ros.bridge.wire import pad_cdr
from gevbev_ros.meter import header_stamp_ns, starts_with_header
from gevbev_ros.rosenv import apply_ros_environment

PROGRESS_PERIOD_S = 2.0
CLOCK_PERIOD_S = 0.05
#: after every waited-for topic has a subscriber: how long the readers get to match us back
#: (s). Our writer sees a reader first; a best-effort message sent before the reader has
#: matched the writer is lost (the writer cannot tell when that happened).
SETTLE_S = 0.5
#: the longest spin while waiting for a frame's outputs or the orchestrator's next line (s):
#: both wake the spin at once; a short one only costs CPU the nodes need (docs/link.md)
IDLE_SPIN_S = 0.25


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="bag_play", description=__doc__)
    p.add_argument("bag", type=Path, help="rosbag2 directory (metadata.yaml + .mcap/.db3)")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1)")
    p.add_argument("--loop", action="store_true", help="restart at the end, until interrupted")
    p.add_argument("--clock", action="store_true", help="publish /clock (for use_sim_time)")
    p.add_argument("--topics", nargs="+", default=None, help="only these topics")
    p.add_argument("--start-offset", type=float, default=0.0, help="skip the first S seconds")
    p.add_argument(
        "--qos",
        action="append",
        default=[],
        metavar="TOPIC=sensor|reliable|latched",
        help="override the QoS of a topic (default: the profile recorded in the bag; without "
        "one, sensor data for clouds, latched for /tf_static and maps, reliable otherwise)",
    )
    p.add_argument(
        "--wait-subscribers",
        type=float,
        default=0.0,
        metavar="S",
        help="before playing, wait up to S seconds until every topic has a subscriber (then "
        f"{SETTLE_S} s more, for the subscribers to match back)",
    )
    p.add_argument(
        "--wait-topics", nargs="+", default=None, help="topics --wait-subscribers checks"
    )
    p.add_argument(
        "--lockstep",
        nargs="+",
        default=None,
        metavar="TOPIC[=N]",
        help="pace by the nodes: after each frame wait for N (default 1) messages stamped with "
        "that frame on every TOPIC (instead of the recorded timing)",
    )
    p.add_argument(
        "--lockstep-timeout",
        type=float,
        default=120.0,
        metavar="S",
        help="go on after S seconds without a frame's outputs (logged and counted)",
    )
    p.add_argument(
        "--step-stdin",
        action="store_true",
        help="with --lockstep: publish each frame when a line arrives on stdin and print "
        "'bag_play: frame done STAMP' once its outputs are there, 'bag_play: matched TOPIC' "
        "on every new match (an orchestrator paces players in several network namespaces); "
        "exit once stdin closes, not after the last frame",
    )
    p.add_argument(
        "--wait-graph",
        nargs="+",
        default=[],
        metavar="TOPIC=P:S",
        help="before playing, wait (up to --wait-subscribers S) until each TOPIC has >= P "
        "publishers and >= S subscribers in the graph (nodes in other hosts discovered)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    args = p.parse_args(argv)
    try:
        args.wait_graph = [_graph_spec(item) for item in args.wait_graph]
    except ValueError:
        p.error(f"--wait-graph {args.wait_graph}: expected TOPIC=P:S, e.g. /cpm/request=1:3")
    if args.step_stdin and not args.lockstep:
        p.error("--step-stdin needs --lockstep TOPIC ...")
    if args.rate <= 0:
        p.error("--rate must be > 0")
    if not (args.bag / "metadata.yaml").is_file():
        p.error(f"{args.bag}: not a rosbag2 directory (no metadata.yaml)")
    return args


def _graph_spec(text: str) -> tuple[str, int, int]:
    topic, _, counts = text.partition("=")
    pubs, _, subs = counts.partition(":")
    return topic, int(pubs), int(subs)


class BagPlayer:
    """Publishes a bag's messages with their recorded timing, scaled by `rate`."""

    def __init__(self, node: Any, args: argparse.Namespace) -> None:
        from rosbags.rosbag2 import Reader

        from gevbev_ros.bridge.msgtypes import message_class

        self.node = node
        self.args = args
        self.reader = Reader(args.bag)
        self.reader.open()
        overrides = dict(item.split("=", 1) for item in args.qos)
        self.publishers: dict[str, Any] = {}
        self.skipped: dict[str, str] = {}
        self.stamped: set[str] = set()  # topics whose type starts with a std_msgs/Header
        self.connections = []
        for conn in self.reader.connections:
            if args.topics is not None and conn.topic not in args.topics:
                continue
            if conn.topic in self.publishers:
                self.connections.append(conn)
                continue
            try:
                cls = message_class(conn.msgtype)
            except (ImportError, AttributeError):
                self.skipped[conn.topic] = conn.msgtype
                continue
            qos = self._qos(conn, overrides.get(conn.topic))
            self.publishers[conn.topic] = node.create_publisher(
                cls,
                conn.topic,
                qos,
                event_callbacks=matched_callbacks(args.step_stdin, conn.topic),
            )
            if starts_with_header(cls):
                self.stamped.add(conn.topic)
            self.connections.append(conn)
        for topic, msgtype in self.skipped.items():
            node.get_logger().warning(f"skipping {topic}: type {msgtype} is not installed")
        self.clock_pub = None
        if args.clock:
            from rosgraph_msgs.msg import Clock

            self.clock_pub = node.create_publisher(Clock, "/clock", 10)
        self.counts: Counter[str] = Counter()
        self.pace = (
            Pace(node, args.lockstep, args.lockstep_timeout, report=args.step_stdin)
            if args.lockstep
            else None
        )
        self.lines: queue.Queue[str] = queue.Queue()
        if args.step_stdin:  # a line wakes the spin (no polling while the orchestrator waits)
            self.line_came = node.create_guard_condition(lambda: None)
            threading.Thread(target=self._read_stdin, daemon=True).start()

    def _read_stdin(self) -> None:
        """Stdin's lines into self.lines ("" at the end), so the node spins while it waits
        (the match events are reported meanwhile)."""
        for line in sys.stdin:
            self.lines.put(line)
            self.line_came.trigger()
        self.lines.put("")
        self.line_came.trigger()

    def _qos(self, conn: Any, override: str | None) -> Any:
        """The profile to offer one connection of the bag with: the override, the recorded
        one, or the default (said in the log when a recorded one cannot be used)."""
        from gevbev_ros.bridge.bag_qos import replay_qos
        from gevbev_ros.bridge.msgtypes import default_qos, qos_from_name

        if override is not None:
            return qos_from_name(override)
        fallback = default_qos(conn.msgtype, conn.topic)
        recorded = getattr(conn.ext, "offered_qos_profiles", [])
        try:
            qos = replay_qos(recorded, fallback)
        except ValueError as exc:
            self.node.get_logger().warning(
                f"{self.args.bag}: topic {conn.topic}: {exc}; offering the default profile "
                f"(or pass --qos {conn.topic}=sensor|reliable|latched)"
            )
            return fallback
        if qos is None:
            if recorded:
                self.node.get_logger().warning(
                    f"{self.args.bag}: topic {conn.topic}: the recorded publishers offered "
                    "different QoS profiles; offering the default profile"
                )
            return fallback
        return qos

    def wait_for_subscribers(self) -> bool:
        import rclpy

        topics = self.args.wait_topics or list(self.publishers)
        deadline = time.monotonic() + self.args.wait_subscribers
        while time.monotonic() < deadline:
            if all(self.publishers[t].get_subscription_count() > 0 for t in topics):
                settled = time.monotonic() + SETTLE_S
                while time.monotonic() < settled:
                    rclpy.spin_once(self.node, timeout_sec=0.05)
                return True
            rclpy.spin_once(self.node, timeout_sec=0.05)
        missing = [t for t in topics if self.publishers[t].get_subscription_count() == 0]
        self.node.get_logger().warning(f"no subscriber after wait on: {', '.join(missing)}")
        return False

    def wait_for_graph(self) -> bool:
        """Wait until every --wait-graph topic has its publishers and subscribers."""
        import rclpy

        def lacking() -> list[str]:
            return [
                f"{t} ({self.node.count_publishers(t)}/{p} pub, "
                f"{self.node.count_subscribers(t)}/{s} sub)"
                for t, p, s in self.args.wait_graph
                if self.node.count_publishers(t) < p or self.node.count_subscribers(t) < s
            ]

        deadline = time.monotonic() + max(self.args.wait_subscribers, 10.0)
        while time.monotonic() < deadline:
            if not lacking():
                return True
            rclpy.spin_once(self.node, timeout_sec=0.05)
        self.node.get_logger().warning(f"graph incomplete after wait: {', '.join(lacking())}")
        return False

    def _publish_clock(self, stamp_ns: int) -> None:
        if self.clock_pub is None:
            return
        from builtin_interfaces.msg import Time
        from rosgraph_msgs.msg import Clock

        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        self.clock_pub.publish(Clock(clock=Time(sec=sec, nanosec=nsec)))

    def _sleep_until(self, wall: float, bag_start_ns: int, wall_start: float) -> None:
        while True:
            now = time.monotonic()
            if now >= wall:
                return
            if self.clock_pub is not None:
                self._publish_clock(bag_start_ns + int((now - wall_start) * self.args.rate * 1e9))
            time.sleep(min(wall - now, CLOCK_PERIOD_S))

    def play_once(self) -> int:
        start = self.reader.start_time + int(self.args.start_offset * 1e9)
        end = self.reader.end_time
        total = sum(
            c.msgcount for c in self.connections
        )  # upper bound when --start-offset skips some
        wall_start = time.monotonic()
        last_report = wall_start
        published = 0
        frame: int | None = None
        for conn, stamp, raw in self.reader.messages(connections=self.connections, start=start):
            if self.pace is not None:  # a frame: the messages stamped alike (header stamps)
                frame_of = header_stamp_ns(raw) if conn.topic in self.stamped else -1
                if frame is not None and frame_of >= 0 and frame_of != frame:
                    self.frame_done(frame)
                new_frame = frame_of >= 0 and frame_of != frame
                if self.args.step_stdin and new_frame and not self.next_step():
                    return published
                frame = frame_of if frame_of >= 0 else frame
            else:
                self._sleep_until(
                    wall_start + (stamp - start) / 1e9 / self.args.rate, start, wall_start
                )
            self._publish_clock(stamp)
            self.publishers[conn.topic].publish(pad_cdr(raw))
            self.counts[conn.topic] += 1
            published += 1
            now = time.monotonic()
            if not self.args.quiet and now - last_report >= PROGRESS_PERIOD_S:
                last_report = now
                rate = published / (now - wall_start)
                eta = (end - stamp) / 1e9 / self.args.rate
                print(
                    f"bag_play: {published}/{total} msgs, bag t={(stamp - start) / 1e9:.1f}/"
                    f"{(end - start) / 1e9:.1f} s, {rate:.1f} msg/s, ETA {eta:.0f} s",
                    flush=True,
                )
        if self.pace is not None and frame is not None:
            self.frame_done(frame)
        return published

    def frame_done(self, frame: int) -> None:
        assert self.pace is not None
        self.pace.wait(frame)
        if self.args.step_stdin:
            print(f"bag_play: frame done {frame}", flush=True)

    def next_step(self) -> bool:
        """Spin until the orchestrator's line: True to publish the next frame, False (end of
        input) to stop."""
        import rclpy

        while True:
            try:
                return self.lines.get_nowait() != ""
            except queue.Empty:
                rclpy.spin_once(self.node, timeout_sec=IDLE_SPIN_S)

    def until_stdin_closes(self) -> None:
        """After the last frame: spin until the orchestrator closes stdin (the lines left are
        for frames the bag does not have). A participant leaving the domain makes every other
        one process its endpoints' removal, so an early exit would load the two cores while
        the other vehicles still answer the last frame's requests."""
        while self.next_step():
            pass

    def drain(self, timeout_s: float = 5.0) -> None:
        """Wait until reliable subscribers acknowledged everything (before the process exits)."""
        from rclpy.duration import Duration

        for pub in self.publishers.values():
            pub.wait_for_all_acked(Duration(seconds=timeout_s))

    def close(self) -> None:
        self.reader.close()


class Pace:
    """Lock-step pacing: counts the messages on the output topics by header stamp (raw
    subscriptions, found through the graph) and waits until a frame's are all there."""

    def __init__(
        self, node: Any, specs: Sequence[str], timeout_s: float, *, report: bool = False
    ) -> None:
        self.node = node
        self.timeout_s = timeout_s
        self.report = report
        self.need: dict[str, int] = {}
        for spec in specs:
            topic, _, n = spec.partition("=")
            self.need[topic] = int(n) if n else 1
        self.seen: Counter[tuple[str, int]] = Counter()
        self.subscriptions: dict[str, Any] = {}
        self.stalls = 0

    def _subscribe(self) -> None:
        from gevbev_ros.bridge.msgtypes import default_qos, message_class

        for topic, types in self.node.get_topic_names_and_types():
            if topic not in self.need or topic in self.subscriptions:
                continue

            def count(raw: bytes, topic: str = topic) -> None:
                self.seen[(topic, header_stamp_ns(raw))] += 1

            self.subscriptions[topic] = self.node.create_subscription(
                message_class(types[0]),
                topic,
                count,
                default_qos(types[0], topic),
                raw=True,
                event_callbacks=matched_callbacks(self.report, topic, subscription=True),
            )

    def connect(self, timeout_s: float) -> bool:
        """Subscribe to every output topic and wait until each has a matched publisher (the
        nodes are up), so no frame's output is missed; False after timeout_s."""
        import rclpy

        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            self._subscribe()
            subs = self.subscriptions.values()
            if len(self.subscriptions) == len(self.need) and all(
                s.get_publisher_count() for s in subs
            ):
                return True
            rclpy.spin_once(self.node, timeout_sec=0.05)
        lacking = [t for t in self.need if t not in self.subscriptions]
        self.node.get_logger().warning(f"lockstep: no publisher on {lacking or list(self.need)}")
        return False

    def missing(self, stamp_ns: int) -> dict[str, int]:
        """{topic: messages still to come} for the frame stamped stamp_ns."""
        return {
            t: n - self.seen[(t, stamp_ns)]
            for t, n in self.need.items()
            if self.seen[(t, stamp_ns)] < n
        }

    def wait(self, stamp_ns: int) -> bool:
        """Spin until the frame's outputs are all there (True) or the timeout passed (False)."""
        import rclpy

        end = time.monotonic() + self.timeout_s
        while self.missing(stamp_ns):
            if len(self.subscriptions) < len(self.need):
                self._subscribe()
            if time.monotonic() > end:
                self.stalls += 1
                self.node.get_logger().warning(
                    f"lockstep: frame {stamp_ns} still lacks {self.missing(stamp_ns)} after "
                    f"{self.timeout_s:.0f} s; going on"
                )
                return False
            rclpy.spin_once(self.node, timeout_sec=IDLE_SPIN_S)  # a message wakes it
        return True


def matched_callbacks(report: bool, topic: str, *, subscription: bool = False) -> Any:
    """Event callbacks that print 'bag_play: matched TOPIC' for each new peer of a publisher
    or subscription on `topic`; None when not reporting."""
    if not report:
        return None
    from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks

    def matched(info: Any) -> None:
        for _ in range(max(info.current_count_change, 0)):
            print(f"bag_play: matched {topic}", flush=True)

    kind = SubscriptionEventCallbacks if subscription else PublisherEventCallbacks
    return kind(matched=matched)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    apply_ros_environment()
    import rclpy

    from gevbev_ros.spin import until_shutdown

    rclpy.init()
    node = rclpy.create_node("bag_play")
    player = BagPlayer(node, args)
    try:
        with until_shutdown(node):
            if args.wait_subscribers > 0:
                player.wait_for_subscribers()
            if player.pace is not None:
                player.pace.connect(max(args.wait_subscribers, 10.0))
            if args.wait_graph:
                player.wait_for_graph()
            if args.step_stdin:
                print("bag_play: stepping (one frame per stdin line)", flush=True)
            while True:
                player.play_once()
                if not args.loop:
                    break
            player.drain()
            summary = ", ".join(f"{t}: {n}" for t, n in sorted(player.counts.items()))
            done = sum(player.counts.values())
            stalls = f", {player.pace.stalls} lockstep stalls" if player.pace else ""
            print(f"bag_play: done, {done} messages ({summary}){stalls}", flush=True)
            if args.step_stdin:  # leaving DDS loads every process while others still answer
                player.until_stdin_closes()
    finally:
        player.close()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
