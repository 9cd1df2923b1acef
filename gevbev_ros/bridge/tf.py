"""A TF buffer for tools without tf2: /tf and /tf_static messages composed along the tree."""

from __future__ import annotations

from typing import Any

import numpy as np

from gevbev_core.data.types import F64
from gevbev_ros.bridge.geometry import matrix_from_transform, ns_from_time

__all__ = ["TfBuffer"]


class TfBuffer:
    """Every transform of the tf2_msgs/TFMessage messages added: static ones at any time,
    dynamic ones at their own stamps (no interpolation: tools look up a frame's stamp)."""

    def __init__(self) -> None:
        self.static: dict[str, tuple[str, F64]] = {}  # child -> (parent, T_parent_from_child)
        self.dynamic: dict[tuple[str, int], tuple[str, F64]] = {}  # (child, stamp ns) -> ...

    def add(self, msg: Any, static: bool) -> None:
        for tf in msg.transforms:
            link = (tf.header.frame_id, matrix_from_transform(tf))
            if static:
                self.static[tf.child_frame_id] = link
            else:
                self.dynamic[(tf.child_frame_id, ns_from_time(tf.header.stamp))] = link

    def lookup(self, parent: str, child: str, stamp_ns: int) -> F64 | None:
        """Float64[4, 4] T_parent_from_child at stamp_ns, or None while a link is missing."""
        t = np.eye(4)
        frame = child
        for _ in range(len(self.static) + len(self.dynamic) + 1):
            if frame == parent:
                return t
            link = self.static.get(frame) or self.dynamic.get((frame, stamp_ns))
            if link is None:
                return None
            frame, t = link[0], link[1] @ t
        raise ValueError(f"TF: a cycle above {child!r}")
