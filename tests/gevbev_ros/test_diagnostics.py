"""A node's health as diagnostic_msgs: OK, WARN when a watched counter grew since the last
report, ERROR when an input is stale; stamped."""

from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.serialization import deserialize_message, serialize_message

from gevbev_ros.diagnostics import ERROR, OK, WARN, Health, health_to_msg


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_levels_follow_inputs_and_counter_growth() -> None:
    clock = Clock()
    health = Health(["points"], ["dropped_stale", "pose_missing"], stale_s=2.0, clock=clock)
    counters = {"clouds": 0}
    r = health.report(counters, "median 12 ms/frame")
    assert (r.level, r.message) == (OK, "median 12 ms/frame")  # not stale yet
    clock.t += 2.5
    r = health.report(counters, "x")
    assert r.level == ERROR and r.message == "no points for 2.5 s (never)"
    health.heard("points")
    counters = {"clouds": 1, "dropped_stale": 2}
    r = health.report(counters, "x")
    assert (r.level, r.message) == (WARN, "dropped_stale +2")
    r = health.report(counters, "x")  # no growth since the last report: OK again
    assert r.level == OK
    clock.t += 3.0
    counters = {"clouds": 1, "dropped_stale": 2, "pose_missing": 1, "bad": 5}
    r = health.report(counters, "x", median_ms="12.0")
    assert r.level == ERROR and r.message == "no points for 3.0 s; pose_missing +1"
    assert r.values == (
        ("median_ms", "12.0"), ("bad", "5"), ("clouds", "1"), ("dropped_stale", "2"),
        ("pose_missing", "1"),
    )  # fmt: skip


def test_the_message_is_stamped_and_carries_the_level() -> None:
    health = Health([], ["late"], clock=Clock())
    report = health.report({"late": 1}, "x", p50="3")
    arr = health_to_msg(report, "gevbev/ego_node/641", "641", 1_700_000_000_123_000_000)
    back = deserialize_message(serialize_message(arr), DiagnosticArray)
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == (1_700_000_000, 123_000_000)
    (status,) = back.status
    assert status.level == DiagnosticStatus.WARN and status.message == "late +1"
    assert status.name == "gevbev/ego_node/641" and status.hardware_id == "641"
    assert [(v.key, v.value) for v in status.values] == [("p50", "3"), ("late", "1")]
