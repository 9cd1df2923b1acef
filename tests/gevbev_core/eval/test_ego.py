"""A cooperative CAV sees the ego car: neither a detection nor an object cell of the result."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gevbev_core.boxes.ego import ego_box, is_ego
from gevbev_core.data.sample import build_sample
from gevbev_core.data.types import Boxes3D, ScenarioFrame
from gevbev_core.eval.cpm_sweep import CpmSweepMeter
from gevbev_core.eval.frame import frame_maps
from gevbev_core.eval.grids import eval_grid, object_gt
from gevbev_core.eval.metrics import Metrics
from gevbev_core.model.gevbev import Prediction
from gevbev_core.model.heads.det import Detections

from .conftest import gt_field, perfect_predictions


def _seeing_the_ego(frame: ScenarioFrame) -> list[Prediction]:
    """perfect_predictions (ego x < 0, cooperator x >= 0), but the cooperator also sees the
    ego car: its box first with the highest score, and object evidence on all of its cells."""
    preds = perfect_predictions(frame, split_x=-1.0e9)  # the cooperator predicts every cell
    truth = build_sample(frame)
    grid = eval_grid()
    cells = grid.cell_centers()
    own = ego_box(frame)
    t_coop_from_ego = np.linalg.inv(truth.t_ego_from_cav[1])
    fid = frame.cavs[1].points.frame_id
    seen = Boxes3D(own[None], "ego").transformed(t_coop_from_ego, fid).data
    d = preds[1].detections
    boxes = np.concatenate([seen, d.boxes])
    scores = np.concatenate([[0.99], d.scores])
    dets = Detections(boxes, scores, scores.copy(), np.ones(len(scores)))
    obj = object_gt(truth.boxes.data, grid) | object_gt(own[None], grid)
    field = gt_field(cells, obj, t_coop_from_ego, fid)
    preds[1] = dataclasses.replace(preds[1], object=field, detections=dets)
    return preds


def _result(maps) -> dict:
    m = Metrics()
    m.add(maps)
    return m.result(variant="gevbev", res=0.4, loc_noise=(0.0, 0.0), seconds={})


def test_the_ego_car_is_no_detection_and_no_object_cell(frame: ScenarioFrame):
    own = ego_box(frame)
    maps = frame_maps(frame, _seeing_the_ego(frame))
    np.testing.assert_array_equal(maps.ego_box, own)
    # The cooperator's evidence does mark the ego's cells as objects...
    assert maps.ego_cells.sum() >= 40  # a car of ~4 x 2 m: ~50 cells of 0.4 m
    assert maps.fused.object.positive[maps.ego_cells].all()
    assert not maps.object_gt[maps.ego_cells].any()
    # ... but its box is not among the fused boxes, and its cells are not scored.
    assert len(maps.fused.boxes) == len(maps.gt_boxes)
    assert not is_ego(maps.fused.boxes, own).any()
    r = _result(maps)
    assert r["object"]["iou_all"] == pytest.approx(100.0)
    assert r["object"]["iou_obs"] == pytest.approx(100.0)
    assert r["detection"]["ap30"] == pytest.approx(100.0)
    assert sum(r["calibration"]["object"]["counts"]) == maps.grid.num_cells - maps.ego_cells.sum()
    # The same in the CPM sweep (share-all and every request).
    meter = CpmSweepMeter((0.5,))
    meter.add(frame, _seeing_the_ego(frame), None)
    for rec in meter.records():
        if rec["layer"] == "object":
            assert rec["iou_all_share_all"] == pytest.approx(100.0)


def test_without_the_rule_the_ego_car_would_count(frame: ScenarioFrame):
    """The ego's cells and box do change the scores when they are counted (the rule is what
    keeps them out, not the data)."""
    maps = frame_maps(frame, _seeing_the_ego(frame))
    fused, gt = maps.fused.object.positive, maps.object_gt
    assert (fused & gt).sum() / (fused | gt).sum() < 0.99
    unfiltered = [p.detections.boxes for p in _seeing_the_ego(frame)]
    assert is_ego(unfiltered[1], Boxes3D(maps.ego_box[None], "e").transformed(
        np.linalg.inv(maps.t_ego_from_cav[1]), "c").data[0]).any()  # fmt: skip
