"""evaluate() and loc_noise_sweep() end to end on a tiny synthetic split with a random model."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from gevbev_core.data.opv2v import Opv2vScenario
from gevbev_core.data.sample import CropRange, build_sample
from gevbev_core.data.types import ScenarioFrame
from gevbev_core.errors import ConfigError, DataFormatError
from gevbev_core.eval import (
    EVAL_SCORE_THRESHOLD,
    Metrics,
    cav_samples,
    evaluate,
    frame_maps,
    loc_noise_sweep,
    predict_frame,
    scenario_folders,
)
from gevbev_core.eval.plots import plot_calibration, plot_frame, plot_loc_noise
from gevbev_core.evidential import EvidenceField
from gevbev_core.model.gevbev import GevBEV, ModelConfig
from gevbev_core.model.heads.dist_fields import SoftmaxField

from .conftest import perfect_predictions

TOP = {
    "road", "object", "detection", "frames", "variant", "ego_only", "res", "calibration",
    "jiou", "iou_frame_mean", "loc_noise", "seconds", "split", "protocol",
}  # fmt: skip
PER_MAP = {"road", "object", "detection", "calibration", "jiou", "iou_frame_mean"}
PER_LAYER = {
    "iou_all", "iou_obs", "calibration_offset", "calibration_offset_weighted",
    "iou_all_frame_mean", "iou_obs_frame_mean", "iou_all_ceiling", "iou_all_ci95",
    "iou_obs_ci95",
}  # fmt: skip
DETECTION = {
    "ap30", "ap50", "ap70", "global", "opencood_default", "ap30_ci95", "ap50_ci95", "ap70_ci95",
}  # fmt: skip


def _png(path: Path) -> tuple[int, int]:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with Image.open(path) as im:
        return im.size


def test_scenario_folders_split_or_scenario(split: Path, tmp_path: Path):
    scenarios = scenario_folders(split)
    assert len(scenarios) == 1
    assert scenario_folders(scenarios[0]) == scenarios
    with pytest.raises(DataFormatError, match="no OPV2V scenario"):
        scenario_folders(tmp_path)
    with pytest.raises(DataFormatError, match="no such folder"):
        scenario_folders(tmp_path / "missing")


def test_each_cav_is_predicted_on_its_own_cloud(frame: ScenarioFrame, model: GevBEV):
    samples = cav_samples(frame, model)
    assert [s.frame_id for s in samples] == [c.points.frame_id for c in frame.cavs]
    for s, cav in zip(samples, frame.cavs, strict=True):
        np.testing.assert_array_equal(s.t_ego_from_cav, np.eye(4)[None])
        assert (s.intensity < 0).sum() > 1000  # free space
        xyz = cav.points.xyz
        np.testing.assert_array_equal(s.points[s.intensity >= 0], xyz[CropRange().contains(xyz)])
    preds = predict_frame(model, frame)
    assert [p.frame_id for p in preds] == [c.points.frame_id for c in frame.cavs]
    assert all(isinstance(p.road, EvidenceField) and len(p.road) > 1000 for p in preds)


def test_evaluate_json_and_plots(split: Path, model: GevBEV, tmp_path: Path):
    r = evaluate(split, model, plots_dir=tmp_path, progress=False)
    assert set(r) == TOP
    assert set(r["ego_only"]) == PER_MAP
    for part in (r, r["ego_only"]):
        for layer in ("road", "object"):
            lr = part[layer]
            assert set(lr) == PER_LAYER
            assert 0 <= lr["iou_obs"] <= 100
            assert lr["iou_all"] <= lr["iou_obs"] + 1e-9
            assert lr["iou_all"] <= lr["iou_all_ceiling"] <= 100
            for key in ("iou_all", "iou_obs"):
                lo, hi = lr[f"{key}_ci95"]
                assert lo <= lr[key] <= hi
            assert lr["iou_all_frame_mean"] == part["iou_frame_mean"][layer]["iou_all"]
            assert len(part["calibration"][layer]["accuracy"]) == 10
        det = part["detection"]
        assert set(det) == DETECTION
        assert det["global"] == {k: det[k] for k in ("ap30", "ap50", "ap70")}
        assert set(det["opencood_default"]) == {"ap30", "ap50", "ap70"}
    assert r["split"] == "test" and r["protocol"]["bootstrap"]["samples"] == 1000
    assert r["protocol"]["detection"]["score_threshold"] == EVAL_SCORE_THRESHOLD
    assert r["frames"] == 2 and r["variant"] == "gevbev" and r["res"] == 0.4
    assert r["loc_noise"] == [0.0, 0.0]
    assert r["seconds"]["per_frame"] > 0 and r["seconds"]["stages"]["model"] > 0
    json.dumps(r, allow_nan=False)  # strict JSON: NaN became null
    # The fused map observes at least what the ego does.
    fused_obs = sum(r["calibration"]["road"]["counts"])
    assert fused_obs > sum(r["ego_only"]["calibration"]["road"]["counts"]) > 10000
    names = sorted(p.name for p in tmp_path.iterdir())
    assert len(names) == 5 and "calibration.png" in names
    for name in names:
        w, h = _png(tmp_path / name)
        assert w > 500 and h > 400


def test_max_frames_and_config_errors(split: Path, model: GevBEV):
    r = evaluate(split, model, max_frames=1, progress=False, res=0.8)
    assert r["frames"] == 1 and r["res"] == 0.8
    assert evaluate(split, model, every=2, progress=False, res=0.8, bootstrap=0)["frames"] == 1
    with pytest.raises(ConfigError, match="every"):
        evaluate(split, model, every=0, progress=False)
    with pytest.raises(ConfigError, match="max_frames"):
        evaluate(split, model, max_frames=0, progress=False)
    with pytest.raises(ConfigError, match="sigmas"):
        evaluate(split, model, loc_noise=(-0.1, 0.0), progress=False)
    with pytest.raises(ConfigError, match="score_threshold"):
        evaluate(split, model, score_threshold=1.0, progress=False)
    with pytest.raises(ConfigError, match="bootstrap"):
        evaluate(split, model, bootstrap=-1, progress=False)
    with pytest.raises(ConfigError, match="as many"):
        loc_noise_sweep(split, model, (0.0, 0.1), (0.0,), progress=False)


def test_loc_noise_sweep(split: Path, model: GevBEV, tmp_path: Path):
    levels = ((0.0, 0.0), (0.5, 1.0))
    rs = loc_noise_sweep(
        split, model, [t for t, _ in levels], [d for _, d in levels], max_frames=1,
        plots_dir=tmp_path, progress=False,
    )  # fmt: skip
    assert [tuple(r["loc_noise"]) for r in rs] == list(levels)
    assert rs[0]["ego_only"] == rs[1]["ego_only"]  # noise only moves the cooperators
    base = evaluate(split, model, max_frames=1, progress=False)
    for key in ("road", "object", "detection", "calibration", "jiou", "ego_only"):
        assert rs[0][key] == base[key]
    noisy = evaluate(split, model, max_frames=1, loc_noise=levels[1], progress=False)
    for key in ("road", "object", "calibration"):
        assert rs[1][key] == noisy[key]
    assert rs[1]["calibration"] != rs[0]["calibration"]
    assert _png(tmp_path / "loc_noise.png")[0] > 500


def test_plots_of_a_perfect_frame(frame: ScenarioFrame, tmp_path: Path):
    maps = frame_maps(frame, perfect_predictions(frame, split_x=0.0))
    paths = plot_frame(maps, tmp_path, kind="ego_only")
    assert [p.name.split("_ego_only_")[1] for p in paths] == ["maps.png", "overlay.png"]
    m = Metrics()
    m.add(maps)
    _png(plot_calibration(m, tmp_path / "cal.png"))
    r = m.result(variant="gevbev", res=0.4, loc_noise=(0.0, 0.0), seconds={})
    _png(plot_loc_noise([r, r], tmp_path / "noise.png"))
    with pytest.raises(ValueError, match="kind"):
        plot_frame(maps, tmp_path, kind="coop")
    assert len(build_sample(frame).boxes) == len(maps.gt_boxes)


def test_bev_variant_through_the_pipeline(split: Path):
    torch.manual_seed(1)
    model = GevBEV(ModelConfig(variant="bev"))
    sc = Opv2vScenario(scenario_folders(split)[0])
    preds = predict_frame(model, sc.read_frame(sc.frame_indices[0]))
    assert all(isinstance(p.object, SoftmaxField) for p in preds)
    r = evaluate(split, model, max_frames=1, progress=False)
    assert r["variant"] == "bev" and r["jiou"]["weight"] == "p_fg"
    assert sum(r["calibration"]["object"]["counts"]) > 10000
    json.dumps(r, allow_nan=False)


def test_stage_two_is_evaluated_beside_its_stage_one_input(split: Path):
    from gevbev_core.model.heads.det import DetHeadConfig
    from gevbev_core.model.heads.roi import RoiHeadConfig

    torch.manual_seed(2)
    det = DetHeadConfig(score_threshold=0.0, pre_nms_max=40)  # untrained: boxes everywhere
    two = GevBEV(ModelConfig(det_head=det, roi_head=RoiHeadConfig()))
    one = GevBEV(ModelConfig(det_head=det))
    one.load_state_dict({k: v for k, v in two.state_dict().items() if not k.startswith("roi_")})
    sc = Opv2vScenario(scenario_folders(split)[0])
    preds = predict_frame(two, sc.read_frame(sc.frame_indices[0]))
    assert all(p.keypoints is not None and len(p.keypoints) > 0 for p in preds)
    r2 = evaluate(split, two, max_frames=1, progress=False)
    r1 = evaluate(split, one, max_frames=1, progress=False)
    for part in ("detection", "ego_only"):
        d2 = r2[part] if part == "detection" else r2[part]["detection"]
        d1 = r1[part] if part == "detection" else r1[part]["detection"]
        assert set(d2) == DETECTION | {"stage_one", "stage_two"}
        # Stage one of the two-stage model is exactly the stage-one-only model's output.
        assert d2["stage_one"] == {k: d1[k] for k in ("ap30", "ap50", "ap70")}
        assert d2["stage_two"] == {k: d2[k] for k in ("ap30", "ap50", "ap70")}
    assert r2["road"] == r1["road"] and r2["object"] == r1["object"]


def test_split_is_read_from_the_folder_layout(split: Path, tmp_path: Path):
    from gevbev_core.eval import data_split

    assert data_split(split) == "test"
    (scenario,) = scenario_folders(split)
    assert data_split(scenario) == "test"
    other = tmp_path / "mine"
    other.mkdir()
    (other / scenario.name).symlink_to(scenario)
    assert data_split(other) == "unknown"


def test_score_threshold_is_the_evaluations_while_it_runs(model: GevBEV):
    from gevbev_core.eval import score_threshold_of

    own = model.det_head.config.score_threshold
    with score_threshold_of(model, 0.05) as thr:
        assert thr == 0.05 == model.det_head.config.score_threshold
    assert model.det_head.config.score_threshold == own
    with score_threshold_of(model, None) as thr:
        assert thr == own
