"""Running a node until it is shut down, without dying in the shutdown race."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

__all__ = ["until_shutdown"]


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
