"""Anchors at the active P4 cells and their IoU-based target assignment (detection stage one)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from gevbev_core.boxes.ops import boxes_iou_bev, points_in_boxes

__all__ = [
    "LABEL_IGNORE",
    "LABEL_NEG",
    "LABEL_POS",
    "AnchorAssignment",
    "assign_anchors",
    "count_points_in_boxes",
    "make_anchors",
]

F64 = NDArray[np.float64]
Fl = NDArray[np.floating]

#: Anchor labels of the classification target.
LABEL_POS, LABEL_NEG, LABEL_IGNORE = 1, 0, -1


def make_anchors(
    centers: Tensor, size: Sequence[float], z: float, yaws: Sequence[float]
) -> Tensor:
    """Float32[M, A, 7] anchors (x, y, z, l, w, h, yaw) at float[M, 2] BEV cell centres.

    All A = len(yaws) anchors of a cell share its centre, the height z and the size (l, w, h);
    anchor a has yaw yaws[a] (rad, REP-103).
    """
    m, a = int(centers.shape[0]), len(yaws)
    out = centers.new_zeros((m, a, 7), dtype=torch.float32)
    out[:, :, 0:2] = centers.to(torch.float32)[:, None, :]
    out[:, :, 2] = float(z)
    dev = centers.device
    out[:, :, 3:6] = torch.tensor([float(s) for s in size], dtype=torch.float32, device=dev)
    out[:, :, 6] = torch.tensor([float(y) for y in yaws], dtype=torch.float32, device=dev)
    return out


def count_points_in_boxes(points: Fl, boxes: Fl) -> NDArray[np.int64]:
    """Int64[N] number of points float[P, 3] inside each box float[N, 7] (3D, boundary in).

    The detection loss drops GT boxes with <= 3 points (method.md section 3).
    """
    inside = points_in_boxes(np.asarray(points, np.float64), boxes)
    return np.asarray(inside.sum(axis=0), np.int64)


@dataclass(frozen=True, eq=False)
class AnchorAssignment:
    """Targets of N anchors of one sample.

    labels: int64[N] LABEL_POS / LABEL_NEG / LABEL_IGNORE (negatives already subsampled);
    gt_index: int64[N] matched GT row for positives, -1 elsewhere; max_iou: float64[N] best BEV
    IoU of each anchor with any used GT box (0 without GT).
    """

    labels: NDArray[np.int64]
    gt_index: NDArray[np.int64]
    max_iou: F64

    @property
    def positives(self) -> NDArray[np.intp]:
        return np.flatnonzero(self.labels == LABEL_POS)


def assign_anchors(
    anchors: Fl,
    gt_boxes: Fl,
    gt_used: NDArray[np.bool_] | None,
    *,
    pos_iou: float,
    neg_iou: float,
    num_negatives: int,
    best_anchor_min_iou: float | None,
    generator: torch.Generator | None = None,
) -> AnchorAssignment:
    """Label anchors float[N, 7] of one sample against its GT boxes float[G, 7] by BEV IoU.

    - positive: best IoU over the used GT boxes > pos_iou, matched to that box; also, when
      best_anchor_min_iou is not None, the best anchor of every used GT box whose IoU is
      >= best_anchor_min_iou (SECOND / OpenCOOD "highest anchor" rule: sparse anchor sites,
      off-centre side views and long vehicles otherwise leave boxes with no positive at all).
      A forced match overrides the anchor's argmax GT.
    - negative: best IoU over ALL GT boxes (used or not) < neg_iou; boxes dropped from training
      (gt_used False, e.g. <= 3 points) are real objects, so anchors on them are ignored rather
      than taught "background". At most num_negatives of them are kept, drawn uniformly with
      `generator` (torch.randperm, so a seeded generator makes it deterministic).
    - ignored: everything else.
    gt_used: bool[G] (None: all used).
    """
    a = np.asarray(anchors, np.float64).reshape(-1, 7)
    g = np.asarray(gt_boxes, np.float64).reshape(-1, 7)
    n = len(a)
    used = np.ones(len(g), bool) if gt_used is None else np.asarray(gt_used, bool)
    if used.shape != (len(g),):
        raise ValueError(f"assign_anchors: gt_used must be bool[{len(g)}], got {used.shape}")
    labels = np.full(n, LABEL_IGNORE, np.int64)
    gt_index = np.full(n, -1, np.int64)
    max_iou = np.zeros(n)
    if n == 0:
        return AnchorAssignment(labels, gt_index, max_iou)
    # boxes_iou_bev only clips footprint pairs near each other: ~40 ms for 16k x 30 boxes.
    iou = boxes_iou_bev(a, g)  # [N, G]
    iou_used = np.where(used[None, :], iou, -1.0)
    if len(g) > 0 and used.any():
        best_gt = np.argmax(iou_used, axis=1)
        max_iou = np.maximum(iou_used[np.arange(n), best_gt], 0.0)
        pos = max_iou > pos_iou
        gt_index[pos] = best_gt[pos]
        if best_anchor_min_iou is not None:
            cols = np.flatnonzero(used)
            best_anchor = np.argmax(iou[:, cols], axis=0)
            ok = iou[best_anchor, cols] >= best_anchor_min_iou
            gt_index[best_anchor[ok]] = cols[ok]
            pos[best_anchor[ok]] = True
        labels[pos] = LABEL_POS
    else:
        pos = np.zeros(n, bool)
    any_iou = iou.max(axis=1) if len(g) > 0 else np.zeros(n)
    neg = np.flatnonzero((any_iou < neg_iou) & ~pos)
    if len(neg) > num_negatives:
        perm = torch.randperm(len(neg), generator=generator)[:num_negatives].numpy()
        neg = np.sort(neg[perm])
    labels[neg] = LABEL_NEG
    return AnchorAssignment(labels, gt_index, max_iou)
