"""A timer armed for the next moment something is due, in place of a polling timer.

A periodic rclpy timer costs its callback's executor round trip at every tick, due or not: a
5 ms deadline poll kept a quarter of a core busy in an idle ego_node (docs/link.md). An Alarm
fires once, at the time it was armed for (the node's clock), and sleeps otherwise.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

__all__ = ["Alarm"]

#: the shortest delay an Alarm is set to (ns): a time already past fires at the next spin
MIN_DELAY_NS = 100_000


class Alarm:
    """Calls `callback()` in the executor once the node's clock reaches the time of the last
    arm(at_ns); arm(None) disarms. Call from the executor thread (callbacks, timers)."""

    def __init__(self, node: Any, callback: Callable[[], None]) -> None:
        self.node, self.callback = node, callback
        self.at_ns: int | None = None
        self._timer = node.create_timer(1.0, self._fire, autostart=False)

    def arm(self, at_ns: int | None) -> None:
        """Fire at `at_ns` (the node clock's ns; one in the past: at once), None: not at all."""
        self.at_ns = at_ns
        if at_ns is None:
            self._timer.cancel()
            return
        now = int(self.node.get_clock().now().nanoseconds)
        self._timer.timer_period_ns = max(at_ns - now, MIN_DELAY_NS)
        self._timer.reset()  # counts the new period from now

    def _fire(self) -> None:
        self._timer.cancel()  # once; the callback arms the next
        self.at_ns = None
        self.callback()
