"""BEV IoU, calibration and JIoU on hand-made cases with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gevbev_core.data.types import GridSpec
from gevbev_core.evidential import EvidenceField, probs_uncertainty
from gevbev_core.metrics import (
    BevIouMeter,
    CalibrationMeter,
    calibration_curve,
    jiou,
    jiou_matched,
    positive_prediction,
)


def m(rows):
    return np.array(rows, bool)


def test_iou_all_and_obs_hand_grid_and_accumulation():
    pred = m([[1, 1, 0], [0, 1, 0], [1, 0, 0]])  # (2, 0) is unobserved: forced negative
    obs = m([[1, 1, 1], [1, 1, 0], [0, 0, 0]])
    gt = m([[1, 0, 0], [0, 1, 1], [0, 0, 1]])
    meter = BevIouMeter()
    meter.add(pred, gt, obs)
    r = meter.result()
    assert r.iou_all == pytest.approx(2 / 5)
    assert r.iou_obs == pytest.approx(2 / 3)
    meter.add(m([[0, 0, 0]] * 3), m([[1, 0, 0], [0, 0, 0], [0, 0, 0]]), np.ones((3, 3), bool))
    meter.add(np.zeros((3, 3), bool), np.zeros((3, 3), bool), obs)  # empty union: no vote
    r = meter.result()
    assert r.frames == 3
    assert r.iou_all == pytest.approx(2 / 6)
    assert r.iou_obs == pytest.approx(2 / 4)
    assert r.iou_all_frame_mean == pytest.approx((2 / 5 + 0) / 2)
    assert r.iou_obs_frame_mean == pytest.approx((2 / 3 + 0) / 2)
    # Ceiling: GT cells observed / GT cells = (2 of 4 in frame 1) + (1 of 1 in frame 2).
    assert r.iou_all_ceiling == pytest.approx(3 / 5)
    assert math.isnan(BevIouMeter().result().iou_all)


def test_iou_ceiling_is_the_perfect_classifier_of_observed_cells():
    rng = np.random.default_rng(3)
    meter, perfect = BevIouMeter(), BevIouMeter()
    for _ in range(4):
        gt, obs, pred = (rng.random(400) < q for q in (0.2, 0.6, 0.3))
        meter.add(pred, gt, obs)
        perfect.add(gt & obs, gt, obs)
    r, p = meter.result(), perfect.result()
    assert r.iou_all_ceiling == pytest.approx(p.iou_all) == pytest.approx(p.iou_all_ceiling)
    assert p.iou_obs == pytest.approx(1.0) and r.iou_all < r.iou_all_ceiling < 1.0


def test_iou_resampled_frames_equal_the_repeated_frames():
    rng = np.random.default_rng(4)
    frames = [tuple(rng.random(300) < q for q in (0.3, 0.25, 0.7)) for _ in range(4)]
    meter = BevIouMeter()
    for f in frames:
        meter.add(*f)
    weights = np.array([[1, 1, 1, 1], [0, 3, 1, 0], [0, 0, 0, 0]])
    all_b, obs_b = meter.resampled(weights)
    for row, w in enumerate(weights[:2]):
        rep = BevIouMeter()
        for f, k in zip(frames, w, strict=True):
            for _ in range(k):
                rep.add(*f)
        assert all_b[row] == pytest.approx(rep.result().iou_all)
        assert obs_b[row] == pytest.approx(rep.result().iou_obs)
    assert math.isnan(all_b[2])
    with pytest.raises(ValueError, match="weights"):
        meter.resampled(np.ones((2, 3)))


def test_positive_prediction_with_threshold():
    e = np.array([[3.0, 1.0], [1.0, 3.0], [0.0, 0.0], [0.4, 0.0]])
    p, u = probs_uncertainty(e)
    np.testing.assert_array_equal(positive_prediction(p), [True, False, False, True])
    np.testing.assert_array_equal(positive_prediction(p, u, 0.5), [True, False, False, False])
    with pytest.raises(ValueError, match="unc"):
        positive_prediction(p, None, 0.5)


def test_iou_from_an_evidence_field_on_a_grid():
    """End to end: a field observes a 2 m disc; GT is a 4-cell square inside it."""
    grid = GridSpec(0.4, 20, 20, -4.0, -4.0)
    f = EvidenceField(np.array([[0.2, 0.2]]), np.array([[5.0, 0.0]]), np.full((1, 4), 0.3), "ego")
    ev, obs = f.draw_observed(grid.cell_centers())
    p, u = probs_uncertainty(ev)
    pos = positive_prediction(p, u, 0.9).reshape(20, 20)
    gt = np.zeros((20, 20), bool)
    gt[10:12, 10:12] = True
    meter = BevIouMeter()
    meter.add(pos, gt, obs.reshape(20, 20))
    r = meter.result()
    inter, union = (pos & gt).sum(), (pos | gt).sum()
    assert r.iou_all == pytest.approx(inter / union) and 0 < r.iou_all < 1
    assert obs.sum() == int(
        (np.hypot(*(grid.cell_centers() - [0.2, 0.2]).T) < 2.0 * (1 - 1e-6)).sum()
    )


def test_calibration_hand_case():
    # bin 0: 2 fg right, 1 bg wrong; bin 3 (u = 0.3 exactly): 1 fg wrong;
    # bin 5: 3 bg, 2 right; bin 9 (u = 1): 1 fg right. Bins 1, 2, 4, 6-8 are empty.
    u = [0.05, 0.05, 0.05, 0.3, 0.55, 0.55, 0.55, 1.0]
    gt = [1, 1, 0, 1, 0, 0, 0, 1]
    pred = [1, 1, 1, 0, 0, 0, 1, 1]
    c = calibration_curve(np.array(pred, bool), np.array(u), np.array(gt, bool))
    np.testing.assert_allclose(c.bin_centers, np.arange(10) / 10 + 0.05)
    np.testing.assert_array_equal(c.counts, [3, 0, 0, 1, 0, 3, 0, 0, 0, 1])
    acc = c.accuracy
    assert acc[0] == pytest.approx(0.5)  # (2/2 + 0/1) / 2, class balanced within the bin
    assert acc[3] == 0.0 and acc[5] == pytest.approx(2 / 3) and acc[9] == 1.0
    assert np.isnan(acc[[1, 2, 4, 6, 7, 8]]).all()
    np.testing.assert_allclose(c.ideal, 1 - c.bin_centers / 2)
    offs = [abs(0.5 - 0.975), abs(0 - 0.825), abs(2 / 3 - 0.725), abs(1 - 0.525)]
    assert c.average_offset == pytest.approx(np.mean(offs))
    # Weighted by the bins' counts 3, 1, 3, 1 of the 8 samples.
    assert c.average_offset_weighted == pytest.approx(np.dot([3, 1, 3, 1], offs) / 8)
    # u = 1 (an observed cell without evidence) is binned in the last bin, [0.9, 1.0].
    assert c.u_one == 1 and c.counts[9] == 1
    # Global balance: each class has 4 samples overall, so weights are equal: plain accuracy.
    g = calibration_curve(np.array(pred, bool), np.array(u), np.array(gt, bool), balance="global")
    assert g.accuracy[0] == pytest.approx(2 / 3)


def test_calibration_meter_accumulates_frames():
    rng = np.random.default_rng(0)
    u, gt, pred = rng.random(500), rng.random(500) < 0.3, rng.random(500) < 0.5
    meter = CalibrationMeter()
    meter.add(pred[:200], u[:200], gt[:200])
    meter.add(pred[200:], u[200:], gt[200:])
    whole = calibration_curve(pred, u, gt)
    np.testing.assert_array_equal(meter.curve().counts, whole.counts)
    np.testing.assert_allclose(meter.curve().accuracy, whole.accuracy)
    # Loop reference of the class-balanced bin accuracy.
    for k in range(10):
        sel = [i for i in range(500) if min(int(u[i] * 10), 9) == k]
        accs = []
        for cls in (False, True):
            members = [i for i in sel if gt[i] == cls]
            if members:
                accs.append(sum(pred[i] == gt[i] for i in members) / len(members))
        assert whole.accuracy[k] == pytest.approx(np.mean(accs))
    with pytest.raises(ValueError, match="balance"):
        CalibrationMeter(balance="none")


def test_jiou_hand_case():
    pts = np.array([[0.5, 0.0], [1.5, 0.0], [2.5, 0.0], [5.0, 0.0]])
    w = np.array([1.0, 2.0, 4.0, 8.0])
    pred = np.array([[1.0, 0.0, 0.0, 2.0, 1.0, 1.0, 0.0]])  # x in [0, 2]
    gt = np.array([[2.0, 0.0, 0.0, 2.0, 1.0, 1.0, 0.0]])  # x in [1, 3]
    j, i = jiou(pts, w, pred, gt)
    assert j == pytest.approx(2 / 7) and i == pytest.approx(1 / 3)
    jm, im = jiou_matched(pts, w, pred, gt)
    np.testing.assert_allclose(jm, [2 / 7])
    np.testing.assert_allclose(im, [1 / 3])
    # Evidence-free detections: nan, not a division error.
    j, i = jiou(pts, np.zeros(4), pred, gt)
    assert math.isnan(j) and i == pytest.approx(1 / 3)
    j, i = jiou(pts, w, np.zeros((0, 7)), np.zeros((0, 7)))
    assert math.isnan(j) and math.isnan(i)
