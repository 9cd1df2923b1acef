"""Stage-two keypoints: the points a CAV shares inside its proposals (coordinates + features)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gevbev_core.boxes.ops import enclosing_aabb_bev, points_in_any_box

__all__ = ["Keypoints", "enlarge_boxes", "keypoint_rows", "stage_two_bytes"]

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Keypoints:
    """Keypoints of one or more CAVs in `frame_id`: xyz float32[Q, 3] (m), features
    float32[Q, C] (the learned keypoint features of the RoI head, C = keypoint_channels)."""

    xyz: F32
    features: F32
    frame_id: str

    def __post_init__(self) -> None:
        xyz = np.ascontiguousarray(self.xyz, np.float32)
        feats = np.ascontiguousarray(self.features, np.float32)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise ValueError(f"Keypoints.xyz must be [Q, 3], got {xyz.shape}")
        if feats.ndim != 2 or feats.shape[0] != xyz.shape[0]:
            raise ValueError(
                f"Keypoints.features must be [Q, C] with Q = {xyz.shape[0]}, got {feats.shape}"
            )
        object.__setattr__(self, "xyz", xyz)
        object.__setattr__(self, "features", feats)

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    @property
    def channels(self) -> int:
        return int(self.features.shape[1])

    @staticmethod
    def empty(frame_id: str, channels: int) -> Keypoints:
        return Keypoints(
            np.zeros((0, 3), np.float32), np.zeros((0, channels), np.float32), frame_id
        )

    def transformed(self, t_new_from_old: F64, frame_id: str) -> Keypoints:
        """The same keypoints in another frame (4x4 rigid transform); features unchanged."""
        t = np.asarray(t_new_from_old, np.float64)
        if t.shape != (4, 4):
            raise ValueError(f"Keypoints.transformed: need a 4x4 transform, got {t.shape}")
        xyz = self.xyz.astype(np.float64) @ t[:3, :3].T + t[:3, 3]
        return Keypoints(xyz.astype(np.float32), self.features, frame_id)

    @staticmethod
    def concat(parts: Sequence[Keypoints], frame_id: str, channels: int) -> Keypoints:
        """All parts (already in `frame_id`) stacked; no parts give an empty set."""
        wrong = [p.frame_id for p in parts if p.frame_id != frame_id]
        if wrong:
            raise ValueError(f"Keypoints.concat: parts in {wrong}, expected {frame_id!r}")
        if not parts:
            return Keypoints.empty(frame_id, channels)
        return Keypoints(
            np.concatenate([p.xyz for p in parts]),
            np.concatenate([p.features for p in parts]),
            frame_id,
        )


def enlarge_boxes(boxes: NDArray[np.floating], margin: float) -> F64:
    """Float64[K, 7]: the boxes with `margin` metres added on every side (l, w, h + 2 margin)."""
    b = np.array(boxes, np.float64).reshape(-1, 7)
    b[:, 3:6] += 2.0 * margin
    return b


#: Cell size (m) of the coarse grid that pre-selects points near a box.
_COARSE_CELL = 2.0


def _near_any_box(xy: NDArray[np.float64], boxes: F64) -> NDArray[np.bool_]:
    """Bool[N]: the point's coarse cell touches a box's BEV bounding rectangle (a superset
    of the points inside, so the exact test runs on few points)."""
    aabb = enclosing_aabb_bev(boxes)
    lo = aabb[:, :2].min(axis=0)
    ij_lo = np.floor((aabb[:, :2] - lo) / _COARSE_CELL).astype(np.int64)
    ij_hi = np.floor((aabb[:, 2:] - lo) / _COARSE_CELL).astype(np.int64)
    shape = ij_hi.max(axis=0) + 1
    marked = np.zeros(shape, np.bool_)
    for (i0, j0), (i1, j1) in zip(ij_lo, ij_hi, strict=True):  # over boxes, not points
        marked[i0 : i1 + 1, j0 : j1 + 1] = True
    ij = np.floor((xy - lo) / _COARSE_CELL).astype(np.int64)
    ok = (ij >= 0).all(axis=1) & (ij < shape).all(axis=1)
    near = np.zeros(len(xy), np.bool_)
    near[ok] = marked[ij[ok, 0], ij[ok, 1]]
    return near


def keypoint_rows(
    xyz: NDArray[np.floating],
    real: NDArray[np.bool_],
    boxes: NDArray[np.floating],
    *,
    margin: float,
    max_keypoints: int,
) -> NDArray[np.int64]:
    """Rows int64[Q] (increasing) of the keypoints among N points xyz float[N, 3].

    Keypoints are real LiDAR points (real bool[N]; free-space points are not shared) inside
    any of the boxes float[K, 7] enlarged by `margin` m on each side. More than max_keypoints
    candidates are thinned to max_keypoints evenly spaced ones (deterministic, so the same
    cloud always shares the same keypoints).
    """
    pts = np.asarray(xyz, np.float64).reshape(-1, 3)
    ok = np.asarray(real, np.bool_).reshape(-1)
    if ok.shape[0] != pts.shape[0]:
        raise ValueError(f"keypoint_rows: {pts.shape[0]} points but {ok.shape[0]} real flags")
    b = np.asarray(boxes, np.float64).reshape(-1, 7)
    cand = np.flatnonzero(ok)
    if len(b) == 0 or len(cand) == 0 or max_keypoints <= 0:
        return np.zeros(0, np.int64)
    big = enlarge_boxes(b, margin)
    cand = cand[_near_any_box(pts[cand, :2], big)]
    rows = cand[points_in_any_box(pts[cand], big)].astype(np.int64)
    if len(rows) > max_keypoints:
        pick = np.linspace(0, len(rows) - 1, max_keypoints).round().astype(np.int64)
        rows = rows[pick]
    return rows


def stage_two_bytes(
    num_proposals: int, *, float32_keypoints: tuple[int, int] = (0, 0), packed_keypoints: int = 0
) -> int:
    """Bytes of one CAV's stage-two share as the CpmResponse carries it (the cpm_meter's
    rule): float32 arrays of proposal centres, sizes, yaws and scores (8 values a box), the
    keypoints either as float32 xyz and features (float32_keypoints = (Q, C): 3 + C values a
    keypoint) or as a COMPACT payload of packed_keypoints bytes; 4 bytes of length per array
    (7 arrays), the uint16 feature dimension and the uint8 encoding."""
    q, c = float32_keypoints
    return 3 + 7 * 4 + 4 * (8 * num_proposals + (3 + c) * q) + packed_keypoints
