"""The ego's own vehicle: which detections and which BEV cells are the ego's car.

Cooperative CAVs see the ego car, so their boxes and their object evidence include it, but it
is not an object of the ego's scene (the ground truth removes it). The rule, applied alike
wherever boxes are fused or object maps are scored (`gevbev eval`, the CPM sweep, ego_node):

- a detection IS the ego when its BEV centre lies inside the ego's box (boundary included) or
  its BEV IoU with the ego's box exceeds EGO_IOU; such detections are dropped from every CAV's
  boxes as received (before late fusion) and again from the refined boxes after stage two;
- the ego's footprint cells are the cells whose centre lies inside the ego's box (BEV,
  boundary included); they are excluded from the object layer's scoring for the prediction and
  for the ground truth alike (not counted in any IoU, calibration or ceiling).

No real vehicle can overlap the ego's box (it would be a collision), so a box that overlaps it
with IoU > 0.1 (e.g. a car-sized box shifted 3.6 m along the ego) is the ego, seen with a
localization error, or a wrong box; a smaller or odd box whose centre is on the ego is too.
Boxes beside the ego (a car 0.3 m away alongside or behind) have IoU 0 and their centre
outside: they are kept.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from gevbev_core.boxes.ops import boxes_iou_bev, points_in_boxes
from gevbev_core.data.types import Boxes3D, ScenarioFrame

__all__ = [
    "DEFAULT_EGO_SIZE",
    "EGO_IOU",
    "EGO_MATCH_RADIUS",
    "drop_ego",
    "drop_ego_per_cav",
    "ego_box",
    "ego_box_index",
    "ego_cells",
    "is_ego",
]

B = NDArray[np.bool_]
F64 = NDArray[np.float64]
Fl = NDArray[np.floating]

#: A detection whose BEV IoU with the ego's box exceeds this is the ego's own car.
EGO_IOU = 0.1
#: The GT box of the ego's vehicle is the box nearest the ego's true position, within this (m).
EGO_MATCH_RADIUS = 1.0
#: (l, w, h) m of the ego's box when no CAV of the frame lists the ego vehicle (OPV2V's anchor).
DEFAULT_EGO_SIZE = (4.41, 1.98, 1.64)


def _box(ego: Fl) -> F64:
    b = np.asarray(ego, np.float64).reshape(-1)
    if b.shape != (7,):
        raise ValueError(f"ego box must be 7 values (x, y, z, l, w, h, yaw), got {b.shape}")
    return b


def is_ego(boxes: Fl, ego: Fl) -> B:
    """Bool[N]: box n (float[N, 7], the ego box's frame) is the ego's car: its BEV centre is
    inside `ego` (float[7]) or their BEV IoU exceeds EGO_IOU."""
    b = np.asarray(boxes, np.float64).reshape(-1, 7)
    e = _box(ego)[None]
    if len(b) == 0:
        return np.zeros(0, np.bool_)
    centre = points_in_boxes(b[:, :2], e)[:, 0]
    return np.asarray(centre | (boxes_iou_bev(b, e)[:, 0] > EGO_IOU), np.bool_)


def drop_ego(boxes: Fl, scores: Fl, ego: Fl) -> tuple[F64, F64]:
    """(boxes float64[K, 7], scores float64[K]): those of `boxes` / `scores` that are not the
    ego's car (is_ego), order kept."""
    b = np.asarray(boxes, np.float64).reshape(-1, 7)
    s = np.asarray(scores, np.float64).reshape(-1)
    if len(s) != len(b):
        raise ValueError(f"drop_ego: {len(b)} boxes but {len(s)} scores")
    keep = ~is_ego(b, ego)
    return b[keep], s[keep]


def _moved(ego: F64, t_new_from_old: Fl) -> F64:
    t = np.asarray(t_new_from_old, np.float64)
    moved: F64 = Boxes3D(ego.reshape(1, 7), "old").transformed(t, "new").data[0]
    return moved


def drop_ego_per_cav(
    boxes_list: Sequence[Fl],
    scores_list: Sequence[Fl],
    transforms_to_ego: Sequence[Fl],
    ego: Fl,
) -> tuple[list[F64], list[F64]]:
    """drop_ego on each CAV's boxes as received, before late fusion: boxes_list[i] float[K_i, 7]
    in CAV i's frame, T_ego_from_cav_i = transforms_to_ego[i] (the poses the fusion uses), the
    ego box float[7] in the ego frame (moved into each CAV's frame for the test)."""
    e = _box(ego)
    if not len(boxes_list) == len(scores_list) == len(transforms_to_ego):
        raise ValueError("drop_ego_per_cav: give one box array, score array and transform per CAV")
    out_b, out_s = [], []
    for b, s, t in zip(boxes_list, scores_list, transforms_to_ego, strict=True):
        kb, ks = drop_ego(b, s, _moved(e, np.linalg.inv(np.asarray(t, np.float64))))
        out_b.append(kb)
        out_s.append(ks)
    return out_b, out_s


def ego_cells(points_xy: Fl, ego: Fl) -> B:
    """Bool[M]: the point (e.g. a cell centre, float[M, 2] in the ego box's frame) lies inside
    the ego's BEV footprint, boundary included (object_gt's rule for GT boxes)."""
    return np.asarray(points_in_boxes(np.asarray(points_xy).reshape(-1, 2), _box(ego)[None])[:, 0])


def ego_box_index(centres_xy: Fl, ego_xy: Fl, radius: float = EGO_MATCH_RADIUS) -> int | None:
    """Index of the box (BEV centres float[N, 2]) that is the ego's vehicle: the nearest to the
    ego's true position ego_xy float[2] if within radius m (same frame), else None."""
    c = np.asarray(centres_xy, np.float64).reshape(-1, 2)
    if len(c) == 0:
        return None
    d = np.hypot(*(c - np.asarray(ego_xy, np.float64).reshape(2)).T)
    j = int(np.argmin(d))
    return j if d[j] <= radius else None


def ego_box(frame: ScenarioFrame, radius: float = EGO_MATCH_RADIUS) -> F64:
    """Float64[7]: the ego vehicle's box in the ego's sensor frame.

    It is the box a cooperative CAV lists for the ego vehicle (the one build_sample removes from
    the GT: the box of any CAV nearest the ego's true_ego_pose, within radius m). When no CAV
    lists it, a DEFAULT_EGO_SIZE box standing on the ego's true pose (centre at half its height
    above the pose, the pose's yaw).
    """
    ego = frame.ego
    data = np.concatenate([c.objects.data for c in frame.cavs]).reshape(-1, 7)
    pose = np.asarray(ego.true_ego_pose, np.float64)
    j = ego_box_index(data[:, :2], pose[:2, 3], radius)
    if j is not None:
        box_map = data[j].copy()
    else:
        length, width, height = DEFAULT_EGO_SIZE
        yaw = float(np.arctan2(pose[1, 0], pose[0, 0]))
        box_map = np.array([*pose[:2, 3], pose[2, 3] + height / 2, length, width, height, yaw])
    return _moved(box_map, np.linalg.inv(np.asarray(ego.lidar_pose, np.float64)))
