"""A node's health as diagnostic_msgs: levels from its counters and the age of its inputs."""

from __future__ import annotations

import time
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from typing import Any

__all__ = [
    "ERROR",
    "OK",
    "WARN",
    "Health",
    "HealthReport",
    "Reporter",
    "health_to_msg",
    "log_matches",
]

OK, WARN, ERROR = 0, 1, 2  # diagnostic_msgs/DiagnosticStatus levels
LEVEL_NAMES = {OK: "OK", WARN: "WARN", ERROR: "ERROR"}


@dataclass(frozen=True)
class HealthReport:
    """One diagnostic status: level (OK, WARN, ERROR), why, and the values to show."""

    level: int
    message: str
    values: tuple[tuple[str, str], ...]


class Health:
    """Tracks a node's inputs and counters between reports.

    ERROR: a watched input has not arrived for `stale_s` seconds (counted from the start when
    it never came); WARN: a counter in `warn_on` grew since the last report (drops, late or
    missing responses, missing poses, bad messages); otherwise OK with the headline. The
    message names every stale input and every grown counter. The clock is monotonic s.
    """

    def __init__(
        self,
        inputs: Collection[str],
        warn_on: Collection[str],
        *,
        stale_s: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.warn_on = tuple(warn_on)
        self.stale_s = stale_s
        self.clock = clock
        now = clock()
        self._since = dict.fromkeys(inputs, now)  # input -> last arrival (or the start)
        self._heard: set[str] = set()
        self._reported: dict[str, int] = {}

    def heard(self, name: str) -> None:
        """Input `name` arrived now."""
        self._since[name] = self.clock()
        self._heard.add(name)

    def report(self, counters: Mapping[str, int], headline: str, **values: str) -> HealthReport:
        """The status now; counter growth is measured from the previous report."""
        now = self.clock()
        stale = {n: now - t for n, t in self._since.items() if now - t > self.stale_s}
        grown = {
            k: counters.get(k, 0) - self._reported.get(k, 0)
            for k in self.warn_on
            if counters.get(k, 0) > self._reported.get(k, 0)
        }
        self._reported = {k: counters.get(k, 0) for k in self.warn_on}
        parts = [
            f"no {n} for {age:.1f} s" + ("" if n in self._heard else " (never)")
            for n, age in sorted(stale.items())
        ]
        parts += [f"{k} +{v}" for k, v in sorted(grown.items())]
        level = ERROR if stale else WARN if grown else OK
        message = "; ".join(parts) if parts else headline
        rows = [(k, v) for k, v in values.items()]
        rows += [(k, str(v)) for k, v in sorted(counters.items())]
        return HealthReport(level, message, tuple(rows))


class Reporter:
    """A node's Health, reported: the periodic log line ("<prefix><LEVEL> <message>; counters
    {...}") and the stamped /diagnostics status `name` of vehicle `hardware_id`."""

    def __init__(self, node: Any, health: Health, name: str, hardware_id: str) -> None:
        from diagnostic_msgs.msg import DiagnosticArray

        self.node, self.health, self.name, self.hardware_id = node, health, name, hardware_id
        self.pub = node.create_publisher(DiagnosticArray, "/diagnostics", 10)

    def heard(self, name: str) -> None:
        """Input `name` arrived now."""
        self.health.heard(name)

    def report(
        self, counters: Mapping[str, int], headline: str, prefix: str, *, publish: bool = True,
        **values: str,
    ) -> HealthReport:  # fmt: skip
        """Log the status now; publish it unless publish is False (the context may be shut
        down, e.g. at exit after Ctrl-C)."""
        report = self.health.report(counters, headline, **values)
        self.node.get_logger().info(
            f"{prefix}{LEVEL_NAMES[report.level]} {report.message}; counters {dict(counters)}"
        )
        if publish:
            now = int(self.node.get_clock().now().nanoseconds)
            self.pub.publish(health_to_msg(report, self.name, self.hardware_id, now))
        return report


def health_to_msg(report: HealthReport, name: str, hardware_id: str, stamp_ns: int) -> Any:
    """A diagnostic_msgs/DiagnosticArray of one status, stamped stamp_ns."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    from gevbev_ros.bridge.geometry import header

    status = DiagnosticStatus(
        level=bytes([report.level]),
        name=name,
        message=report.message,
        hardware_id=hardware_id,
        values=[KeyValue(key=k, value=v) for k, v in report.values],
    )
    return DiagnosticArray(header=header(stamp_ns, ""), status=[status])


def log_matches(log: Any, name: str) -> Any:
    """Subscription event callbacks that log each publisher the input `name` gains or loses
    ("input points: publisher matched (1 now)"): what a user looks for when an input stays
    silent, and how an orchestrator knows a restarted node can receive (a best-effort message
    sent before the reader matched is lost)."""
    from rclpy.event_handler import SubscriptionEventCallbacks

    def matched(info: Any) -> None:
        if info.current_count_change:
            change = "matched" if info.current_count_change > 0 else "left"
            log.info(f"input {name}: publisher {change} ({info.current_count} now)")

    return SubscriptionEventCallbacks(matched=matched)
