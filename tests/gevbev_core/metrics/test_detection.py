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


def _opencood_frame_order_ap(frames, iou_thr):
    """OpenCOOD's documented evaluation with global_sort_detections off, written out slowly:
    per frame, detections by descending score each take the best remaining GT (popped when
    the IoU reaches the threshold); the frames' tp / fp lists are appended in frame order and
    the cumulative precision / recall of that list give VOC-2010 AP."""
    from gevbev_core.boxes.ops import boxes_iou_bev

    tp_all, fp_all, n_gt = [], [], 0
    for det, sc, gt in frames:
        n_gt += len(gt)
        remaining = list(range(len(gt)))
        for d in np.argsort(-np.asarray(sc), kind="stable"):
            ious = [boxes_iou_bev(det[d : d + 1], gt[g : g + 1])[0, 0] for g in remaining]
            if not remaining or max(ious) < iou_thr:
                tp_all.append(0)
                fp_all.append(1)
                continue
            tp_all.append(1)
            fp_all.append(0)
            remaining.pop(int(np.argmax(ious)))
    ctp, cfp = np.cumsum(tp_all), np.cumsum(fp_all)
    rec = list(ctp / n_gt)
    prec = list(ctp / np.maximum(ctp + cfp, 1))
    mrec, mpre = [0.0, *rec, 1.0], [0.0, *prec, 0.0]
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    return sum(
        (mrec[i] - mrec[i - 1]) * mpre[i] for i in range(1, len(mrec)) if mrec[i] != mrec[i - 1]
    )


def test_global_and_frame_ranking_differ_where_a_low_score_fp_comes_first():
    # Frame 1: its only detection is an FP at 0.3; frame 2: a TP at 0.9 (2 GT in all).
    # Global: TP (0.9), FP (0.3): precision 1 at recall 1/2: AP = 0.5.
    # Frame order (OpenCOOD's default): FP, TP: precision 1/2 at recall 1/2: AP = 0.25.
    frames = [
        (arr(car(40.0)), np.array([0.3]), arr(car(0.0))),
        (arr(car(0.0)), np.array([0.9]), arr(car(0.0))),
    ]
    meter = DetectionApMeter()
    for f in frames:
        meter.add(*f)
    assert meter.ap("global")[0.5] == pytest.approx(0.5)
    assert meter.ap("frame")[0.5] == pytest.approx(0.25)
    assert meter.ap()[0.5] == meter.ap("global")[0.5]
    # The other way round: a high-score FP in the last frame costs the global ranking more.
    other = DetectionApMeter()
    other.add(arr(car(0.0)), np.array([0.4]), arr(car(0.0)))
    other.add(arr(car(40.0), car(0.0)), np.array([0.95, 0.5]), arr(car(0.0)))
    # global: FP .95, TP .5, TP .4: precision 0, 1/2, 2/3, envelope 2/3 at both recalls;
    # frame order: TP .4, then FP .95, TP .5: precision 1, 1/2, 2/3.
    assert other.ap("global")[0.5] == pytest.approx(2 / 3)
    assert other.ap("frame")[0.5] == pytest.approx(0.5 + 0.5 * 2 / 3)
    with pytest.raises(ValueError, match="ranking"):
        meter.ap("per_frame")


def test_one_frame_ranks_alike():
    meter = DetectionApMeter()
    meter.add(arr(car(50.0), car(0.0), car(10.0)), np.array([0.9, 0.8, 0.7]), arr(car(0), car(10)))
    assert meter.ap("frame") == meter.ap("global")


def test_frame_ranking_against_opencoods_documented_procedure():
    rng = np.random.default_rng(5)
    frames = []
    for _ in range(6):
        gt = arr(*(car(x, y, rng.uniform(-3, 3)) for x, y in rng.uniform(-40, 40, (5, 2))))
        det = gt[rng.permutation(5)[:4]].copy()
        det[:, :2] += rng.normal(0, 0.6, (4, 2))
        dup = det[:1].copy()
        dup[:, 0] += 0.2
        det = np.concatenate([det, arr(car(60.0, 60.0)), dup])
        frames.append((det, rng.random(len(det)), gt))
    meter = DetectionApMeter()
    for f in frames:
        meter.add(*f)
    for t in (0.3, 0.5, 0.7):
        assert meter.ap("frame")[t] == pytest.approx(_opencood_frame_order_ap(frames, t))


def test_resampled_ap_equals_the_ap_of_the_repeated_frames():
    rng = np.random.default_rng(8)
    frames = []
    for f in range(5):
        gt = arr(*(car(10.0 * k, 3.0 * f) for k in range(3)))
        det = gt.copy()
        det[:, 0] += rng.normal(0, 1.0, 3)
        det = np.concatenate([det, arr(car(-30.0, 3.0 * f))])
        frames.append((det, rng.random(4), gt))
    meter = DetectionApMeter()
    for fr in frames:
        meter.add(*fr)
    weights = np.array([[1, 1, 1, 1, 1], [0, 2, 0, 3, 0], [5, 0, 0, 0, 0], [0, 0, 0, 0, 0]])
    boot = meter.ap_resampled(weights)
    for row, w in enumerate(weights):
        repeated = DetectionApMeter()
        for fr, k in zip(frames, w, strict=True):
            for _ in range(k):
                repeated.add(*fr)
        want = repeated.ap()
        for t in meter.iou_thresholds:
            if math.isnan(want[t]):
                assert math.isnan(boot[t][row])
            else:
                assert boot[t][row] == pytest.approx(want[t], abs=1e-12), (row, t)
    with pytest.raises(ValueError, match="weights"):
        meter.ap_resampled(np.ones((2, 4)))
