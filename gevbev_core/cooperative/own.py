"""The ego's own stage-two share: its proposals and keypoints of its last frames, by stamp."""

from __future__ import annotations

import time
from collections import OrderedDict
from typing import TYPE_CHECKING, TypeVar

import numpy as np

from gevbev_core.cpm.select import StageTwoShare
from gevbev_core.data.types import F64

if TYPE_CHECKING:
    from gevbev_core.model.heads.keypoints import Keypoints

__all__ = ["OwnShares"]

T = TypeVar("T")


class OwnShares:
    """The ego's own cav_node publishes its proposals and keypoints on their own topics, each
    stamped with its frame; late box fusion takes them for the frame of a request. Keeps the
    parts of the `keep` newest frames of each."""

    def __init__(self, keep: int = 10) -> None:
        self.keep = keep
        self._proposals: OrderedDict[int, tuple[F64, F64]] = OrderedDict()
        self._keypoints: OrderedDict[int, Keypoints] = OrderedDict()

    def add_proposals(self, stamp_ns: int, boxes: np.ndarray, scores: np.ndarray) -> None:
        """boxes [N, 7] and scores [N] in the ego's sensor frame."""
        value = (np.asarray(boxes, np.float64), np.asarray(scores, np.float64))
        self._add(self._proposals, stamp_ns, value)

    def add_keypoints(self, stamp_ns: int, keypoints: Keypoints) -> None:
        self._add(self._keypoints, stamp_ns, keypoints)

    def _add(self, table: OrderedDict[int, T], stamp_ns: int, value: T) -> None:
        table[stamp_ns] = value
        while len(table) > self.keep:
            table.popitem(last=False)

    def has_keypoints(self, stamp_ns: int) -> bool:
        return stamp_ns in self._keypoints

    def share(self, stamp_ns: int, wait_s: float = 0.0) -> StageTwoShare | None:
        """The share of frame `stamp_ns`: its proposals (none came: an empty set) and its
        keypoints (none came: None); None when neither came within `wait_s` (the parts come
        on their own topics and may trail the answers: another thread adds them)."""
        end = time.monotonic() + wait_s
        while stamp_ns not in self._proposals and time.monotonic() < end:
            time.sleep(0.002)
        props, keypoints = self._proposals.get(stamp_ns), self._keypoints.get(stamp_ns)
        if props is None and keypoints is None:
            return None
        boxes, scores = props if props is not None else (np.zeros((0, 7)), np.zeros(0))
        return StageTwoShare(boxes, scores, keypoints)
