"""Metric plumbing with hand-made predictions equal to the GT, the noise path, JIoU pairs."""

from __future__ import annotations

import numpy as np
import pytest

from gevbev_core.data.sample import build_sample
from gevbev_core.data.types import ScenarioFrame
from gevbev_core.eval.frame import frame_context, frame_maps
from gevbev_core.eval.metrics import Metrics, jiou_pairs
from gevbev_core.metrics.detection import match_frame

from .conftest import PERFECT_EVIDENCE, perfect_predictions

SECONDS = {"total": 0.0}


def _result(*frames) -> dict:
    m = Metrics()
    for f in frames:
        m.add(f)
    return m.result(variant="gevbev", res=0.4, loc_noise=(0.0, 0.0), seconds=SECONDS)


def test_ego_predicting_the_gt_scores_100(frame: ScenarioFrame):
    maps = frame_maps(frame, perfect_predictions(frame))
    assert maps.road_gt.sum() > 1000 and maps.object_gt.sum() > 100 and len(maps.gt_boxes) > 3
    assert maps.road_valid.all()
    r = _result(maps)
    for part in (r, r["ego_only"]):
        for layer in ("road", "object"):
            assert part[layer]["iou_all"] == pytest.approx(100.0)
            assert part[layer]["iou_obs"] == pytest.approx(100.0)
            assert part["iou_frame_mean"][layer]["iou_all"] == pytest.approx(100.0)
            # Every cell has u = 2 / (E + 2) < 0.1 and is right: bin 0, accuracy 1, ideal 0.975.
            cal = part["calibration"][layer]
            scored = maps.grid.num_cells - (maps.ego_cells.sum() if layer == "object" else 0)
            assert cal["counts"][0] == scored and sum(cal["counts"][1:]) == 0
            assert cal["accuracy"][0] == pytest.approx(1.0)
            assert part[layer]["calibration_offset"] == pytest.approx(0.025)
        hundred = {"ap30": 100.0, "ap50": 100.0, "ap70": 100.0}
        det = part["detection"]
        assert {k: det[k] for k in hundred} == hundred
        assert det["global"] == det["opencood_default"] == hundred
        assert det["ap50_ci95"] == [100.0, 100.0]  # one frame: every resample is the same
        for layer in ("road", "object"):
            assert part[layer]["iou_all_ci95"] == [pytest.approx(100.0)] * 2
        assert part["jiou"]["pairs"] == len(maps.gt_boxes)
        assert part["jiou"]["mean"] == pytest.approx(1.0)
        assert part["jiou"]["box_iou_mean"] == pytest.approx(1.0)
    # The fused boxes: the cooperator's copies of the same boxes are suppressed by late fusion.
    assert len(maps.fused.boxes) == len(maps.gt_boxes)
    np.testing.assert_allclose(maps.fused.object.evidence[:, 0].max(), PERFECT_EVIDENCE, 1e-4)


def test_fused_halves_through_the_true_transform_score_100(frame: ScenarioFrame):
    """The ego predicts x < 0, the cooperator x >= 0 in its own frame: only the fused map is
    complete, so the transforms into the cooperator's frame are the right ones."""
    maps = frame_maps(frame, perfect_predictions(frame, split_x=0.0))
    r = _result(maps)
    for layer in ("road", "object"):
        assert r[layer]["iou_all"] == pytest.approx(100.0)
        assert r[layer]["iou_obs"] == pytest.approx(100.0)
    gt_right = maps.road_gt & (maps.grid.cell_centers()[:, 0] >= 2.0)
    assert gt_right.sum() > 200  # the ego misses real road
    assert r["ego_only"]["road"]["iou_all"] < 95.0
    assert not maps.ego_only.road.observed[gt_right].any()
    assert maps.fused.road.observed.all()


def test_localization_noise_moves_only_the_cooperators(frame: ScenarioFrame):
    preds = perfect_predictions(frame, split_x=0.0)
    ctx = frame_context(frame, preds, 0.4, build_sample(frame).crop)
    clean = ctx.maps((0.0, 0.0), None)
    noisy = ctx.maps((0.5, 1.0), np.random.default_rng(7))
    true = build_sample(frame).t_ego_from_cav
    np.testing.assert_array_equal(noisy.t_ego_from_cav[0], np.eye(4))
    np.testing.assert_allclose(clean.t_ego_from_cav, true)
    assert np.abs(noisy.t_ego_from_cav[1] - true[1]).max() > 1e-3
    np.testing.assert_array_equal(noisy.gt_boxes, clean.gt_boxes)  # GT never moves
    again = ctx.maps((0.5, 1.0), np.random.default_rng(7))
    np.testing.assert_array_equal(again.t_ego_from_cav, noisy.t_ego_from_cav)
    rc, rn = _result(clean), _result(noisy)
    assert rn["ego_only"] == rc["ego_only"]
    assert rn["road"]["iou_all"] < rc["road"]["iou_all"] == pytest.approx(100.0)
    assert rn["object"]["iou_all"] < 99.0
    with pytest.raises(ValueError, match="rng"):
        frame_maps(frame, preds, loc_noise=(0.1, 0.0))


def test_predictions_must_match_the_frames_cavs(frame: ScenarioFrame):
    preds = perfect_predictions(frame)
    with pytest.raises(ValueError, match="one Prediction per CAV"):
        frame_maps(frame, preds[::-1])


def test_jiou_pairs_are_match_frames_true_positives():
    rng = np.random.default_rng(4)
    gt = np.c_[rng.uniform(-30, 30, (12, 2)), np.full(12, -1.0), np.tile([4.4, 2.0, 1.6], (12, 1))]
    gt = np.c_[gt, rng.uniform(-np.pi, np.pi, 12)]
    pred = gt[rng.permutation(12)[:9]].copy()
    pred[:, :2] += rng.normal(0, 0.8, (9, 2))
    pred = np.concatenate([pred, pred[:2] + np.array([0.3, 0.2, 0, 0, 0, 0, 0.1])])  # dups
    scores = rng.random(len(pred))
    for thr in (0.1, 0.5):
        pi, gi = jiou_pairs(pred, scores, gt, thr)
        tp = match_frame(pred, scores, gt, thr)
        np.testing.assert_array_equal(np.sort(pi), np.flatnonzero(tp))
        assert len(set(gi.tolist())) == len(gi)  # one-to-one
    e = np.zeros(0, np.int64)
    for a, b in (jiou_pairs(np.zeros((0, 7)), [], gt), jiou_pairs(pred, scores, np.zeros((0, 7)))):
        np.testing.assert_array_equal(a, e)
        np.testing.assert_array_equal(b, e)


def test_no_frames_gives_nulls_not_nans():
    r = Metrics().result(variant="bev", res=0.4, loc_noise=(0.1, 0.2), seconds=SECONDS)
    assert r["frames"] == 0 and r["road"]["iou_all"] is None
    assert r["detection"]["ap50"] is None and r["jiou"]["mean"] is None
    assert r["loc_noise"] == [0.1, 0.2]
