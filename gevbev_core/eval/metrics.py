"""Accumulating the evaluation metrics of FrameMaps over frames, and their JSON layout."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gevbev_core.boxes.ego import EGO_IOU
from gevbev_core.boxes.ops import boxes_iou_bev
from gevbev_core.eval.frame import LAYERS, FrameMaps, MapSet
from gevbev_core.metrics.bev import (
    BevIouMeter,
    BevIouResult,
    CalibrationCurve,
    CalibrationMeter,
    jiou_matched,
)
from gevbev_core.metrics.bootstrap import (
    BOOTSTRAP_SAMPLES,
    BOOTSTRAP_SEED,
    CI_LEVEL,
    frame_weights,
    percentile_ci,
)
from gevbev_core.metrics.detection import RANKINGS, DetectionApMeter

__all__ = ["JIOU_MATCH_IOU", "KindMeters", "Metrics", "jiou_pairs"]

F64 = NDArray[np.float64]
Fl = NDArray[np.floating]
I64 = NDArray[np.int64]

#: A detection and a GT box form a JIoU pair when their BEV IoU reaches this (greedy in
#: descending score). Low on purpose: the paper discusses JIoU of badly aligned boxes too.
JIOU_MATCH_IOU = 0.1
AP_KEYS = {0.3: "ap30", 0.5: "ap50", 0.7: "ap70"}


def jiou_pairs(
    pred_boxes: Fl, scores: Fl, gt_boxes: Fl, iou_thr: float = JIOU_MATCH_IOU
) -> tuple[I64, I64]:
    """Matched (detection, GT) index pairs int64[P] each: detections in descending score take
    the unmatched GT box of highest BEV IoU when it is >= iou_thr (match_frame's rule)."""
    sc = np.asarray(scores, np.float64).reshape(-1)
    iou = boxes_iou_bev(pred_boxes, gt_boxes)
    pi: list[int] = []
    gi: list[int] = []
    if iou.shape[1] == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    free = np.ones(iou.shape[1], bool)
    for d in np.argsort(-sc, kind="stable"):  # over boxes: the matching is sequential
        cand = np.where(free, iou[d], -1.0)
        g = int(np.argmax(cand))
        if cand[g] >= iou_thr:
            pi.append(int(d))
            gi.append(g)
            free[g] = False
    return np.array(pi, np.int64), np.array(gi, np.int64)


def _finite(x: float) -> float | None:
    return None if not math.isfinite(x) else float(x)


def _pct(x: float) -> float | None:
    return None if not math.isfinite(x) else 100.0 * float(x)


def _pct_ci(values: F64) -> list[float | None]:
    lo, hi = percentile_ci(values)
    return [_pct(lo), _pct(hi)]


@dataclass
class KindMeters:
    """Meters of one way of perceiving (ego-only or fused) over frames.

    Per layer: BevIouMeter over the evaluated cells (road: cells with road GT; objects: all
    cells but the ego's footprint), CalibrationMeter over the evaluated observed cells
    (class-balanced per bin, method.md section 6). Detection: DetectionApMeter
    of the boxes against the GT boxes. JIoU: see Metrics.
    """

    iou: dict[str, BevIouMeter] = field(default_factory=lambda: {k: BevIouMeter() for k in LAYERS})
    calibration: dict[str, CalibrationMeter] = field(
        default_factory=lambda: {k: CalibrationMeter() for k in LAYERS}
    )
    ap: DetectionApMeter = field(default_factory=DetectionApMeter)
    ap_stage_one: DetectionApMeter | None = None
    jiou: list[F64] = field(default_factory=list)
    jiou_box_iou: list[F64] = field(default_factory=list)
    softmax: bool = False

    def add(self, maps: MapSet, frame: FrameMaps) -> None:
        # Objects: every cell but the ego's footprint (boxes.ego), for prediction and GT alike.
        valid = {"road": frame.road_valid, "object": ~frame.ego_cells}
        gt = {"road": frame.road_gt, "object": frame.object_gt}
        for name in LAYERS:
            lm, v = maps.layer(name), valid[name]
            self.softmax = lm.evidence is None
            # A frame without GT for the layer (no road raster) adds empty counts: no vote, but
            # every meter keeps one entry per frame (the bootstrap draws frames).
            self.iou[name].add(lm.positive[v], gt[name][v], lm.observed[v])
            o = v & lm.observed
            self.calibration[name].add(lm.positive[o], lm.unc[o], gt[name][o])
        self.ap.add(maps.boxes, maps.scores, frame.gt_boxes)
        if maps.stage_one_boxes is not None and maps.stage_one_scores is not None:
            if self.ap_stage_one is None:
                self.ap_stage_one = DetectionApMeter()
            self.ap_stage_one.add(maps.stage_one_boxes, maps.stage_one_scores, frame.gt_boxes)
        pi, gi = jiou_pairs(maps.boxes, maps.scores, frame.gt_boxes)
        if len(pi):
            cells = frame.grid.cell_centers()
            j, i = jiou_matched(cells, maps.object.weight, maps.boxes[pi], frame.gt_boxes[gi])
            self.jiou.append(j)
            self.jiou_box_iou.append(i)

    def result(self, frame_weights: NDArray[np.integer] | None = None) -> dict[str, Any]:
        """The per-map part of the JSON (see Metrics). frame_weights int[B, F]: bootstrap
        draws of the frames (bootstrap.frame_weights) for the *_ci95 intervals; None: none."""
        ious: dict[str, BevIouResult] = {k: self.iou[k].result() for k in LAYERS}
        curves: dict[str, CalibrationCurve] = {k: self.calibration[k].curve() for k in LAYERS}
        out: dict[str, Any] = {}
        for k in LAYERS:
            r = ious[k]
            out[k] = {
                "iou_all": _pct(r.iou_all),
                "iou_obs": _pct(r.iou_obs),
                "calibration_offset": _finite(curves[k].average_offset),
                "calibration_offset_weighted": _finite(curves[k].average_offset_weighted),
                "iou_all_frame_mean": _pct(r.iou_all_frame_mean),
                "iou_obs_frame_mean": _pct(r.iou_obs_frame_mean),
                "iou_all_ceiling": _pct(r.iou_all_ceiling),
            }
            if frame_weights is not None:
                all_b, obs_b = self.iou[k].resampled(frame_weights)
                out[k]["iou_all_ci95"] = _pct_ci(all_b)
                out[k]["iou_obs_ci95"] = _pct_ci(obs_b)
        out["detection"] = self._detection(self.ap, frame_weights)
        if self.ap_stage_one is not None:
            # Stage two is the model's output (the keys above); stage one is its input.
            ap1 = self.ap_stage_one.ap()
            ap2 = self.ap.ap()
            out["detection"]["stage_one"] = {AP_KEYS[t]: _pct(ap1[t]) for t in ap1}
            out["detection"]["stage_two"] = {AP_KEYS[t]: _pct(ap2[t]) for t in ap2}
        out["calibration"] = {
            k: {
                "u": [float(x) for x in curves[k].bin_centers],
                "accuracy": [_finite(float(x)) for x in curves[k].accuracy],
                "counts": [int(x) for x in curves[k].counts],
                "ideal": [float(x) for x in curves[k].ideal],
                "u_one": curves[k].u_one,
            }
            for k in LAYERS
        }
        j = np.concatenate([np.zeros(0), *self.jiou])
        bi = np.concatenate([np.zeros(0), *self.jiou_box_iou])
        ok = np.isfinite(j)
        out["jiou"] = {
            "mean": _finite(float(j[ok].mean())) if ok.any() else None,
            "box_iou_mean": _finite(float(bi[ok].mean())) if ok.any() else None,
            "pairs": int(ok.sum()),
            "match_iou": JIOU_MATCH_IOU,
            "weight": "p_fg" if self.softmax else "e_fg",
        }
        out["iou_frame_mean"] = {
            k: {
                "iou_all": _pct(ious[k].iou_all_frame_mean),
                "iou_obs": _pct(ious[k].iou_obs_frame_mean),
            }
            for k in LAYERS
        }
        return out

    @staticmethod
    def _detection(
        meter: DetectionApMeter, frame_weights: NDArray[np.integer] | None
    ) -> dict[str, Any]:
        ranked = {r: meter.ap(r) for r in RANKINGS}
        out: dict[str, Any] = {AP_KEYS[t]: _pct(ranked["global"][t]) for t in meter.iou_thresholds}
        for ranking, name in (("global", "global"), ("frame", "opencood_default")):
            out[name] = {AP_KEYS[t]: _pct(ranked[ranking][t]) for t in meter.iou_thresholds}
        if frame_weights is not None:
            boot = meter.ap_resampled(frame_weights)
            for t in meter.iou_thresholds:
                out[f"{AP_KEYS[t]}_ci95"] = _pct_ci(boot[t])
        return out

    def curves(self) -> dict[str, CalibrationCurve]:
        return {k: self.calibration[k].curve() for k in LAYERS}


@dataclass
class Metrics:
    """All metrics of an evaluation run, ego-only and fused.

    Headline IoUs are POOLED over frames (sum of intersections / sum of unions); the
    per-frame means are beside them (<layer>.iou_all_frame_mean, and under iou_frame_mean),
    with bootstrap intervals over frames (*_ci95) and the IoU_all ceiling. IoU_all counts
    unobserved cells as negative predictions; IoU_obs uses the observed cells only. JIoU: for
    the pairs of jiou_pairs (detection, GT box) at BEV IoU >= JIOU_MATCH_IOU, JIoU = sum of
    the object weight over the cell centres inside both boxes / sum over the cells inside
    either (the paper's "evidence in the detection" vs "all evidence describing the object");
    the weight is the object foreground evidence e_fg of the same map (ego-only or fused), or
    p_fg at observed cells for the softmax `bev` variant. Reported as the mean over pairs
    with some weight.
    """

    ego_only: KindMeters = field(default_factory=KindMeters)
    fused: KindMeters = field(default_factory=KindMeters)
    frames: int = 0

    def add(self, frame: FrameMaps) -> None:
        self.ego_only.add(frame.ego_only, frame)
        self.fused.add(frame.fused, frame)
        self.frames += 1

    def result(
        self,
        *,
        variant: str,
        res: float,
        loc_noise: tuple[float, float],
        seconds: dict[str, Any],
        split: str = "unknown",
        score_threshold: float | None = None,
        bootstrap: int = BOOTSTRAP_SAMPLES,
        bootstrap_seed: int = BOOTSTRAP_SEED,
    ) -> dict[str, Any]:
        """The JSON layout of `gevbev eval` (IoU and AP in %, NaN as None).

        split: the split the frames come from; score_threshold: the stage-one score above
        which boxes entered the PR curves (None: the model's own); bootstrap: resampled sets
        of frames behind every *_ci95 (0: no intervals), drawn with bootstrap_seed. Ego-only
        and fused figures are resampled with the same draws (paired).
        """
        w = (
            frame_weights(self.frames, bootstrap, bootstrap_seed)
            if bootstrap > 0 and self.frames > 0
            else None
        )
        return {
            "variant": variant,
            "split": split,
            "frames": self.frames,
            "res": float(res),
            "loc_noise": [float(loc_noise[0]), float(loc_noise[1])],
            **self.fused.result(w),
            "ego_only": self.ego_only.result(w),
            "protocol": protocol(score_threshold, bootstrap, bootstrap_seed),
            "seconds": seconds,
        }


def protocol(score_threshold: float | None, bootstrap: int, bootstrap_seed: int) -> dict[str, Any]:
    """How the figures of a `gevbev eval` JSON were made (its "protocol" key)."""
    return {
        "iou": "pooled over frames (sum of intersections / sum of unions); *_frame_mean: mean "
        "of per-frame IoUs over frames with a non-empty union; *_ceiling: IoU_all of a perfect "
        "classifier of the observed cells (|GT & observed| / |GT|)",
        "cells": "road: cells with road GT; object: all cells but the ego's footprint "
        "(cell centres inside the ego's box), prediction and GT alike",
        "calibration": "observed cells, 10 bins of u of width 0.1 (u = 1 in the last, closed "
        "bin), class-balanced accuracy per bin; offset = mean |accuracy - (1 - u/2)| over "
        "non-empty bins, _weighted: weighted by the bins' cell counts",
        "detection": {
            "score_threshold": score_threshold,
            "threshold_on": "stage-one sigmoid(cls) of each CAV's boxes (before fusion)",
            "match": "per frame, greedy in descending score, BEV rotated IoU, one GT per box",
            "range": "GT boxes and detections count when their BEV centre is inside +-50 m "
            "(x and y) of the ego's LiDAR",
            "ego": f"a box whose centre is in the ego's box or whose BEV IoU with it exceeds "
            f"{EGO_IOU} is dropped (each CAV's boxes before late fusion, and after stage two)",
            "global": "detections ranked by score over all frames, VOC all-point AP (the "
            "headline ap30/ap50/ap70)",
            "opencood_default": "frame after frame in evaluation order, by score within a "
            "frame (OpenCOOD's calculate_ap with global_sort_detections off), VOC all-point AP",
        },
        "bootstrap": {
            "unit": "frame",
            "samples": int(bootstrap),
            "seed": int(bootstrap_seed),
            "interval": f"percentile, {100 * CI_LEVEL:.0f} %",
        },
    }
