"""Detection AP (OpenCOOD convention) on hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gevbev_core.metrics import DetectionApMeter, match_frame, voc_ap


def car(x, y=0.0, yaw=0.0):
    return [x, y, 0.0, 4.0, 2.0, 1.6, yaw]


def arr(*boxes):
    return np.array(boxes, np.float64).reshape(-1, 7)


def test_perfect_detections_give_ap_one():
    meter = DetectionApMeter()
    for f in range(3):
        gt = arr(car(10.0 * f), car(10.0 * f, 5.0, 1.0))
        meter.add(gt.copy(), np.array([0.9, 0.8]), gt)
    assert meter.ap() == {0.3: 1.0, 0.5: 1.0, 0.7: 1.0}


def test_false_positive_ranked_first():
    # precision [0, 1/2, 2/3] at recall [0, 1/2, 1]: AP = 1/2 * 2/3 + 1/2 * 2/3.
    meter = DetectionApMeter()
    gt = arr(car(0.0), car(10.0))
    meter.add(arr(car(50.0), car(0.0), car(10.0)), np.array([0.9, 0.8, 0.7]), gt)
    assert meter.ap()[0.5] == pytest.approx(2 / 3)


def test_false_positive_ranked_last_and_missed_gt():
    meter = DetectionApMeter()
    meter.add(arr(car(0.0), car(10.0), car(50.0)), np.array([0.9, 0.8, 0.7]), arr(car(0), car(10)))
    assert meter.ap()[0.5] == pytest.approx(1.0)
    meter = DetectionApMeter()
    meter.add(arr(car(0.0)), np.array([0.9]), arr(car(0.0), car(10.0)))
    assert meter.ap()[0.7] == pytest.approx(0.5)


def test_iou_thresholds_and_duplicates():
    # Shifted by 1 m along the length: IoU = 3 / 5, a TP at 0.3 and 0.5, an FP at 0.7.
    # The duplicate of the same GT is an FP at every threshold.
    meter = DetectionApMeter()
    meter.add(arr(car(1.0), car(1.05)), np.array([0.9, 0.5]), arr(car(0.0)))
    ap = meter.ap()
    assert ap[0.3] == pytest.approx(1.0) and ap[0.5] == pytest.approx(1.0)
    assert ap[0.7] == 0.0


def test_ranking_across_frames_and_frames_without_gt():
    meter = DetectionApMeter()
    meter.add(arr(car(0.0)), np.array([0.95]), arr())  # no GT in this frame: an FP
    meter.add(arr(car(0.0)), np.array([0.9]), arr(car(0.0)))
    meter.add(arr(), np.array([]), arr(car(3.0, 7.0)))  # missed GT, no detections
    # Ranked FP (0.95), TP (0.9): precision 1/2 at recall 1/2.
    assert meter.ap()[0.5] == pytest.approx(0.25)
    assert math.isnan(DetectionApMeter().ap()[0.5])


def test_greedy_matching_follows_score():
    gt = arr(car(0.0), car(3.0))
    # The top-scored detection (IoU 2.6/5.4 with GT 0, 2.4/5.6 with GT 1) takes GT 0; the
    # second one would have matched GT 0 well but only GT 1 is left (IoU 1.2/6.8): an FP.
    det = arr(car(1.4), car(0.2))
    tp = match_frame(det, np.array([0.9, 0.8]), gt, 0.3)
    np.testing.assert_array_equal(tp, [True, False])
    assert match_frame(det, np.array([0.9, 0.8]), arr(), 0.5).tolist() == [False, False]


def test_voc_ap_matches_hand_envelope():
    rec = np.array([0.2, 0.4, 0.4, 0.8])
    prec = np.array([1.0, 0.5, 0.4, 0.6])
    # envelope: 1.0 on (0, .2], 0.6 on (.2, .8]: AP = 0.2 + 0.6 * 0.6
    assert voc_ap(rec, prec) == pytest.approx(0.2 + 0.36)
