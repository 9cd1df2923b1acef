"""Alarm: fires once at the time it was armed for (not before it), a new
arm replaces the old one, arm(None) disarms; and an idle node spends no wake-ups on it."""

from __future__ import annotations

import time


def _spin_for(node, seconds: float) -> int:
    """Spin `node` for `seconds`; how many callbacks ran."""
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    end, woken = time.monotonic() + seconds, 0
    while time.monotonic() < end:
        before = time.monotonic()
        executor.spin_once(timeout_sec=end - before)
        woken += time.monotonic() < end
    executor.remove_node(node)
    return woken


def test_fires_once_at_the_time_armed_for_and_can_be_moved_or_disarmed(node) -> None:
    from gevbev_ros.alarm import Alarm

    fired: list[int] = []
    alarm = Alarm(node, lambda: fired.append(node.get_clock().now().nanoseconds))
    now = node.get_clock().now().nanoseconds
    alarm.arm(now + 400_000_000)
    alarm.arm(now + 100_000_000)  # moved earlier: fires then, once
    _spin_for(node, 0.6)
    assert len(fired) == 1, fired
    assert 100e6 <= fired[0] - now < 300e6, (fired[0] - now) / 1e6  # not before; a loaded CI
    assert alarm.at_ns is None

    alarm.arm(node.get_clock().now().nanoseconds + 100_000_000)
    alarm.arm(None)  # disarmed: never fires
    _spin_for(node, 0.3)
    assert len(fired) == 1

    alarm.arm(node.get_clock().now().nanoseconds - 5_000_000)  # in the past: at once
    _spin_for(node, 0.1)
    assert len(fired) == 2


def test_a_callback_that_rearms_runs_again_and_an_idle_alarm_does_not_wake(node) -> None:
    from gevbev_ros.alarm import Alarm

    fired: list[int] = []

    def again() -> None:
        fired.append(1)
        if len(fired) < 3:
            alarm.arm(node.get_clock().now().nanoseconds + 20_000_000)

    alarm = Alarm(node, again)
    alarm.arm(node.get_clock().now().nanoseconds + 20_000_000)
    _spin_for(node, 0.3)
    assert len(fired) == 3
    # nothing armed: the executor sleeps (a 5 ms poll would have run ~100 times)
    assert _spin_for(node, 0.5) == 0
