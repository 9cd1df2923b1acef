"""Shared fixtures of the evaluation tests: a tiny synthetic split, its first frame, a model."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from gevbev_core.data.opv2v import Opv2vScenario
from gevbev_core.data.sample import build_sample
from gevbev_core.data.synth import generate
from gevbev_core.data.types import ScenarioFrame
from gevbev_core.eval.grids import eval_grid, object_gt, road_gt
from gevbev_core.evidential import EvidenceField
from gevbev_core.model.gevbev import GevBEV, ModelConfig, Prediction
from gevbev_core.model.heads.det import Detections

#: Evidence of the hand-made "perfect" fields: u = 2 / (E + 2) ~ 0.004.
PERFECT_EVIDENCE = 500.0


@pytest.fixture(scope="session")
def split(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A test split of one scenario, 2 frames of 2 CAVs, 32 beams."""
    root = tmp_path_factory.mktemp("eval_synth")
    generate(
        root, scenarios=1, frames=2, cavs=2, seed=3, beams=32, split="test",
        points_format="bin", progress=False,
    )  # fmt: skip
    return root / "test"


@pytest.fixture(scope="session")
def frame(split: Path) -> ScenarioFrame:
    sc = Opv2vScenario(next(p for p in sorted(split.iterdir()) if p.is_dir()))
    return sc.read_frame(sc.frame_indices[0])


@pytest.fixture(scope="session")
def model() -> GevBEV:
    torch.manual_seed(0)
    return GevBEV(ModelConfig()).eval()


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    # Two cores shared by several people: more torch threads only fight each other.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def gt_field(xy_ego: np.ndarray, positive: np.ndarray, t_cav_from_ego: np.ndarray, fid: str):
    """A Gaussian EvidenceField of one CAV whose centres sit where the ego's cell centres
    xy_ego land in that CAV's frame (full 4x4 transform of z = 0 points), with evidence
    (E, 0) on positive cells and (0, E) elsewhere and sigmas so small (0.02 m) that the
    neighbours 0.4 m away add exp(-200) ~ 0: drawn at those cells it gives the GT."""
    homo = np.c_[xy_ego, np.zeros(len(xy_ego)), np.ones(len(xy_ego))]
    centers = (homo @ np.asarray(t_cav_from_ego).T)[:, :2].astype(np.float32)
    ev = np.where(positive[:, None], [PERFECT_EVIDENCE, 0.0], [0.0, PERFECT_EVIDENCE])
    return EvidenceField(centers, ev.astype(np.float32), np.full((len(ev), 4), 0.02), fid)


def perfect_predictions(
    frame: ScenarioFrame, *, res: float = 0.4, split_x: float | None = None
) -> list[Prediction]:
    """Hand-made predictions equal to the GT of the ego's evaluation grid, and GT boxes.

    split_x None: the ego predicts every cell, the other CAVs nothing. Else the ego predicts
    the cells with x < split_x, the first cooperative CAV those with x >= split_x (in its own
    frame, through the TRUE T_ego_from_cav), the others nothing. Every CAV reports the GT
    boxes, in its own frame.
    """
    truth = build_sample(frame)
    grid = eval_grid(res)
    cells = grid.cell_centers()
    road, _ = road_gt(frame.ego.road, grid)
    obj = object_gt(truth.boxes.data, grid)
    out = []
    for k, cav in enumerate(frame.cavs):
        fid = cav.points.frame_id
        t_cav_from_ego = np.linalg.inv(truth.t_ego_from_cav[k])
        if split_x is None:
            mine = np.full(len(cells), k == 0)
        else:
            mine = (cells[:, 0] < split_x) if k == 0 else (cells[:, 0] >= split_x) & (k == 1)
        boxes = truth.boxes.transformed(t_cav_from_ego, fid).data
        scores = np.linspace(0.9, 0.6, len(boxes))
        dets = Detections(boxes, scores, scores.copy(), np.ones(len(boxes)))
        fields = [gt_field(cells[mine], gt[mine], t_cav_from_ego, fid) for gt in (road, obj)]
        out.append(Prediction(fid, fields[0], fields[1], dets))
    return out
