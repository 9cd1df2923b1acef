"""Detection average precision at BEV rotated IoU thresholds (OpenCOOD / VOC convention)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from gevbev_core.boxes.ops import boxes_iou_bev

__all__ = ["RANKINGS", "DetectionApMeter", "match_frame", "voc_ap", "weighted_ap"]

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


#: How detections are ranked into one precision/recall curve over the frames:
#: "global": by score over all frames (VOC, COCO, OpenCOOD with global_sort_detections on);
#: "frame": frame after frame in evaluation order, by score within each frame (OpenCOOD's
#: default, global_sort_detections off).
RANKINGS = ("global", "frame")


def weighted_ap(tp: NDArray[np.bool_], weights: Fl, n_gt: Fl) -> F64:
    """VOC all-point AP of ranked detections whose copies are counted `weights` times.

    tp bool[D] in rank order; weights float[B, D] (or [D]) how often each detection counts
    (a bootstrap draw of its frame), n_gt float[B] (or scalar) the GT boxes so counted.
    Float64[B]: the AP of each row (nan where n_gt == 0). With all weights 1 this is voc_ap of
    the curve; k adjacent copies of a detection give the AP of the list holding them k times.
    """
    t = np.asarray(tp, bool)
    w = np.atleast_2d(np.asarray(weights, np.float64))
    ngt = np.broadcast_to(np.asarray(n_gt, np.float64), (w.shape[0],))
    if w.shape[1] != len(t):
        raise ValueError(f"weighted_ap: {len(t)} detections but weights for {w.shape[1]}")
    ctp = np.cumsum(w * t, axis=1)
    cfp = np.cumsum(w * ~t, axis=1)
    seen = ctp + cfp
    prec = np.divide(ctp, seen, out=np.zeros_like(ctp), where=seen > 0)
    envelope = np.maximum.accumulate(prec[:, ::-1], axis=1)[:, ::-1]
    gained = (w * t * envelope).sum(axis=1)
    ap: F64 = np.divide(gained, ngt, out=np.full(len(ngt), np.nan), where=ngt > 0)
    return ap


@dataclass
class DetectionApMeter:
    """Accumulates detections frame by frame and reports AP per IoU threshold.

    Matching is per frame (match_frame, greedy in descending score, one GT per detection);
    ranking (RANKINGS) only decides how the frames' matched detections form one curve.
    """

    iou_thresholds: tuple[float, ...] = IOU_THRESHOLDS
    _scores: list[F64] = field(default_factory=list)
    _tps: dict[float, list[NDArray[np.bool_]]] = field(default_factory=dict)
    _gts: list[int] = field(default_factory=list)

    @property
    def n_gt(self) -> int:
        return int(sum(self._gts))

    @property
    def frames(self) -> int:
        return len(self._gts)

    def add(self, pred_boxes: Fl, scores: Fl, gt_boxes: Fl) -> None:
        """One frame: detections [N, 7] with scores [N] and GT boxes [G, 7], same frame."""
        sc = np.asarray(scores, np.float64).ravel()
        self._scores.append(sc)
        for t in self.iou_thresholds:
            self._tps.setdefault(t, []).append(match_frame(pred_boxes, sc, gt_boxes, t))
        self._gts.append(int(np.asarray(gt_boxes).reshape(-1, 7).shape[0]))

    def _order(self, ranking: str) -> NDArray[np.int64]:
        if ranking not in RANKINGS:
            raise ValueError(f"DetectionApMeter: ranking must be in {RANKINGS}, got {ranking!r}")
        if ranking == "global":
            scores = np.concatenate([np.zeros(0), *self._scores])
            return np.argsort(-scores, kind="stable")
        parts, start = [np.zeros(0, np.int64)], 0
        for sc in self._scores:
            parts.append(start + np.argsort(-sc, kind="stable"))
            start += len(sc)
        return np.concatenate(parts)

    def ap(self, ranking: str = "global") -> dict[float, float]:
        """AP per threshold over all frames with detections ranked as `ranking` says
        (RANKINGS; VOC all-point interpolation, voc_ap); nan without GT boxes."""
        order = self._order(ranking)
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

    def ap_resampled(self, frame_weights: NDArray[np.integer]) -> dict[float, F64]:
        """Global-ranking AP per threshold of B resampled sets of frames: frame_weights
        int[B, F] = how often each of the F frames is drawn (a bootstrap); float64[B] each."""
        w = np.asarray(frame_weights, np.float64)
        if w.ndim != 2 or w.shape[1] != self.frames:
            raise ValueError(
                f"DetectionApMeter.ap_resampled: weights must be [B, {self.frames}], got {w.shape}"
            )
        order = self._order("global")
        frame_of = np.concatenate(
            [np.zeros(0, np.int64), *(np.full(len(s), f) for f, s in enumerate(self._scores))]
        )[order]
        n_gt = w @ np.asarray(self._gts, np.float64)
        out = {}
        for t in self.iou_thresholds:
            tp = np.concatenate([np.zeros(0, bool), *self._tps.get(t, [])])[order]
            rows = [  # chunks of rows bound the [rows, detections] temporaries
                weighted_ap(tp, w[lo : lo + 100][:, frame_of], n_gt[lo : lo + 100])
                for lo in range(0, len(w), 100)
            ]
            out[t] = np.concatenate(rows)
        return out
