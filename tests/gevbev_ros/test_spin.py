"""until_shutdown: a node survives the shutdown race and still reports real failures."""

from __future__ import annotations

import pytest


def _spin(node) -> None:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from gevbev_ros.spin import until_shutdown

    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    with until_shutdown(node):
        while node.context.ok():
            executor.spin_once(timeout_sec=0.1)
    assert not rclpy.ok(context=node.context)


def test_a_callback_failing_because_of_the_shutdown_ends_the_spin_quietly(node) -> None:
    import rclpy

    def timer() -> None:  # what a SIGINT during a timer does: the context goes first
        rclpy.shutdown(context=node.context)
        node.get_topic_names_and_types()  # RCLError: context is invalid

    node.create_timer(0.01, timer)
    _spin(node)


def test_a_failure_while_running_propagates(node) -> None:
    def timer() -> None:
        raise ValueError("a real bug")

    node.create_timer(0.01, timer)
    with pytest.raises(ValueError, match="a real bug"):
        _spin(node)
