"""Running a node until it is shut down, without dying in the shutdown race; main() of a node."""

from __future__ import annotations

import importlib
import json
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, TypeVar

__all__ = ["preload", "report_on_exit", "run_node", "until_shutdown"]

T = TypeVar("T")


def preload(*modules: str) -> None:
    """Import now, before the node says "ready", what its callbacks import lazily: on the
    first message it would cost seconds of CPU (torch is 2.5 CPU-s) while the vehicles answer
    their first requests (docs/link.md)."""
    for name in modules:
        importlib.import_module(name)


@contextmanager
def until_shutdown(node: Any) -> Iterator[None]:
    """Run the spin loop inside: Ctrl-C and an external shutdown end it quietly, and so does a
    callback that fails because the context went invalid under it. A SIGINT that lands while a
    timer runs makes rcl raise RCLError ("context is invalid") out of e.g.
    get_topic_names_and_types() or publish(), which rclpy.spin re-raises: without this the
    node would exit 1 with a traceback after a clean Ctrl-C. A failure while the context is
    still valid propagates."""
    from rclpy.executors import ExternalShutdownException

    try:
        yield
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if node.context.ok():
            raise


def report_on_exit(label: str) -> Callable[[Any], None]:
    """run_node's on_exit for a wrapper with final() -> dict (and optionally close() and
    summary(publish)): close it, log its last summary without publishing (the context may be
    shut down), print "<label> final: <JSON of final()>" (what the demo and tests read)."""

    def done(wrapper: Any) -> None:
        if hasattr(wrapper, "close"):
            wrapper.close()
        if hasattr(wrapper, "summary"):
            wrapper.summary(publish=False)
        print(f"{label} final: {json.dumps(wrapper.final())}", flush=True)

    return done


def run_node(
    name: str,
    build: Callable[[Any], T],
    argv: Sequence[str] | None = None,
    *,
    on_exit: Callable[[T], None] | None = None,
) -> int:
    """main() of a node executable: init, create the node `name` (remappable: __node, __ns),
    build the wrapper around it, print "<fully qualified name>: ready", spin until Ctrl-C or
    shutdown, then on_exit (the context may be shut down already: log, do not publish).
    A wrapper that cannot be built (bad parameters, missing weights) gives exit code 2."""
    from gevbev_ros.rosenv import apply_ros_environment

    apply_ros_environment()
    import rclpy

    rclpy.init(args=list(argv) if argv is not None else sys.argv)
    node = rclpy.create_node(name)
    try:
        wrapper = build(node)
    except Exception as exc:
        node.get_logger().fatal(f"cannot start: {exc}")
        node.destroy_node()
        rclpy.try_shutdown()
        return 2
    print(f"{node.get_fully_qualified_name()}: ready", flush=True)
    try:
        with until_shutdown(node):
            rclpy.spin(node)
    finally:
        if on_exit is not None:
            on_exit(wrapper)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
