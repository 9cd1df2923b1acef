"""Detection average precision at BEV rotated IoU thresholds (OpenCOOD / VOC convention)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from gevbev_core.boxes.ops import boxes_iou_bev

__all__ = ["DetectionApMeter", "match_frame", "voc_ap"]

F64 = NDArray[np.float64]
Fl = NDArray[np.floating]

#: The thresholds OpenCOOD and the paper report.
IOU_THRESHOLDS = (0.3, 0.5, 0.7)


def match_frame(pred_boxes: Fl, scores: Fl, gt_boxes: Fl, iou_thr: float) -> NDArray[np.bool_]:
    """Bool[N] true positives of one frame's detections, greedy in descending score.

    Each detection takes the unmatched GT box of highest BEV IoU; it is a TP when that IoU is
    >= iou_thr (the GT is then used up), else an FP (OpenCOOD's caculate_tp_fp).
    """
    sc = np.asarray(scores, np.float64).ravel()
    tp = np.zeros(len(sc), bool)
    iou = boxes_iou_bev(pred_boxes, gt_boxes)
    if iou.shape[0] != len(sc):
        raise ValueError(f"match_frame: {iou.shape[0]} boxes but {len(sc)} scores")
    if iou.shape[1] == 0:
        return tp
    free = np.ones(iou.shape[1], bool)
    for d in np.argsort(-sc, kind="stable"):  # over detections: matching is sequential
        cand = np.where(free, iou[d], -1.0)
        g = int(np.argmax(cand))
        if cand[g] >= iou_thr:
            tp[d] = True
            free[g] = False
    return tp


def voc_ap(recall: F64, precision: F64) -> float:
    """VOC all-point interpolated AP of a precision/recall curve in detection order."""
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    i = np.flatnonzero(mrec[1:] != mrec[:-1]) + 1
    return float(((mrec[i] - mrec[i - 1]) * mpre[i]).sum())


@dataclass
class DetectionApMeter:
    """Accumulates detections over frames and reports AP per IoU threshold."""

    iou_thresholds: tuple[float, ...] = IOU_THRESHOLDS
    _scores: list[F64] = field(default_factory=list)
    _tps: dict[float, list[NDArray[np.bool_]]] = field(default_factory=dict)
    n_gt: int = 0

    def add(self, pred_boxes: Fl, scores: Fl, gt_boxes: Fl) -> None:
        """One frame: detections [N, 7] with scores [N] and GT boxes [G, 7], same frame."""
        sc = np.asarray(scores, np.float64).ravel()
        self._scores.append(sc)
        for t in self.iou_thresholds:
            self._tps.setdefault(t, []).append(match_frame(pred_boxes, sc, gt_boxes, t))
        self.n_gt += int(np.asarray(gt_boxes).reshape(-1, 7).shape[0])

    def ap(self) -> dict[float, float]:
        """AP per threshold over all frames (detections ranked by score across frames); nan
        without GT boxes."""
        scores = np.concatenate([np.zeros(0), *self._scores])
        order = np.argsort(-scores, kind="stable")
        out: dict[float, float] = {}
        for t in self.iou_thresholds:
            if self.n_gt == 0:
                out[t] = float("nan")
                continue
            tp = np.concatenate([np.zeros(0, bool), *self._tps.get(t, [])])[order]
            ctp = np.cumsum(tp)
            cfp = np.cumsum(~tp)
            rec = ctp / self.n_gt
            prec = ctp / np.maximum(ctp + cfp, 1)
            out[t] = voc_ap(rec.astype(np.float64), prec.astype(np.float64))
        return out
