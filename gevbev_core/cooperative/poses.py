"""A CAV's recent sensor poses by time stamp: which pose belongs to a LiDAR frame."""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np

from gevbev_core.cpm.select import is_rigid
from gevbev_core.data.types import F64

__all__ = ["PoseBook"]


class PoseBook:
    """The last `keep` poses t_map_from_sensor float64[4, 4] by stamp (ns); thread-safe.

    A frame takes the pose of its own stamp, or the nearest one within tolerance_ns (counted
    by the caller as not exact); otherwise it has no pose: a frame without a pose is skipped,
    never placed at the origin.
    """

    def __init__(self, keep: int = 40, tolerance_ns: int = 50_000_000) -> None:
        self.keep = keep
        self.tolerance_ns = tolerance_ns
        self._poses: OrderedDict[int, F64] = OrderedDict()
        self._lock = threading.Lock()

    def add(self, stamp_ns: int, t_map_from_sensor: F64) -> None:
        """Keep a pose; ValueError unless it is a finite rigid 4x4 transform."""
        t = np.asarray(t_map_from_sensor, np.float64)
        if not is_rigid(t):
            raise ValueError("pose is not a finite rigid 4x4 transform")
        with self._lock:
            self._poses[stamp_ns] = t
            while len(self._poses) > self.keep:
                self._poses.popitem(last=False)

    def at(self, stamp_ns: int) -> tuple[F64, bool] | None:
        """(pose, exact) for a frame at stamp_ns, or None when no pose is near enough."""
        with self._lock:
            if stamp_ns in self._poses:
                return self._poses[stamp_ns], True
            if not self._poses:
                return None
            nearest = min(self._poses, key=lambda s: abs(s - stamp_ns))
            if abs(nearest - stamp_ns) > self.tolerance_ns:
                return None
            return self._poses[nearest], False
