"""The training loop: a few steps lower the loss on a fixed batch; checkpoints reload to
identical outputs; KL annealing ends at 1; a resumed run continues the uninterrupted run's
loss trajectory; a checkpoint of other settings is refused."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from gevbev_core.errors import ConfigError
from gevbev_core.model.checkpoint import checkpoint_summary, load_checkpoint, save_checkpoint
from gevbev_core.model.gevbev import GevBEV, ModelConfig
from gevbev_core.train.data import collate, list_items, load_item
from gevbev_core.train.loop import TrainConfig, run, train_device
from gevbev_core.train.source import FolderSource
from gevbev_core.train.stage_one import StageOne
from tests.gevbev_core.train.tiny import tiny_model

TINY = dict(batch_size=2, micro_batch=1, threads=1, log_every=1, milestones=(0.5,))


def _loss(model: GevBEV, points, targets) -> float:
    torch.manual_seed(123)  # the same centre dropout every time
    out = model(points)
    loss, _ = model.loss(
        out, targets, epoch=0.0, annealing_epochs=1.0, generator=torch.Generator().manual_seed(5)
    )
    return float(loss.detach())


def test_training_steps_lower_the_loss_on_a_fixed_batch(scene: Path) -> None:
    torch.manual_seed(0)
    config = tiny_model()
    model = GevBEV(config).train()
    items = list_items(scene)
    batch = [load_item(items[i], config, np.random.default_rng(i), augment=False) for i in (0, 1)]
    points, targets = collate(batch)
    before = _loss(model, points, targets)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    for _ in range(4):
        torch.manual_seed(123)
        out = model(points)
        loss, terms = model.loss(out, targets, epoch=0.0, annealing_epochs=1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        assert np.isfinite(terms["loss"])
    assert _loss(model, points, targets) < before


def test_checkpoint_reloads_to_identical_outputs(scene: Path, tmp_path: Path) -> None:
    torch.manual_seed(1)
    config = ModelConfig()
    model = GevBEV(config).eval()
    items = list_items(scene)
    sample = load_item(items[0], config, np.random.default_rng(0), augment=False)
    points, _ = collate([sample])
    path = tmp_path / "m.pt"
    save_checkpoint(path, {"model_config": config.to_dict(), "model": model.state_dict()})
    again, _ = load_checkpoint(path)
    a, b = model.predict(points, ["f"])[0], again.predict(points, ["f"])[0]
    np.testing.assert_array_equal(a.road.evidence, b.road.evidence)
    np.testing.assert_array_equal(a.object.sigmas, b.object.sigmas)
    np.testing.assert_array_equal(a.detections.boxes, b.detections.boxes)


def _train(scene: Path, out: Path, config: TrainConfig) -> dict:
    torch.manual_seed(7)
    stage = StageOne(GevBEV(tiny_model()))
    source = FolderSource(scene, stage.model.config, seed=3, workers=0)
    return run(stage, source, out, config, log=lambda _: None)


def test_kl_annealing_reaches_one_at_the_last_step(scene: Path, tmp_path: Path) -> None:
    res = _train(scene, tmp_path / "a.pt", TrainConfig(steps=3, **TINY))
    assert [h["kl_weight"] for h in res["history"]] == pytest.approx([1 / 3, 2 / 3, 1.0])
    half = _train(scene, tmp_path / "b.pt", TrainConfig(steps=2, annealing=0.5, **TINY))
    assert [h["kl_weight"] for h in half["history"]] == [1.0, 1.0]


def test_a_resumed_run_continues_the_same_loss_trajectory(scene: Path, tmp_path: Path) -> None:
    config = TrainConfig(steps=4, **TINY)
    whole = _train(scene, tmp_path / "whole.pt", config)
    out = tmp_path / "split.pt"
    first = _train(scene, out, dataclasses.replace(config, stop_after_steps=2))
    assert not first["done"] and first["step"] == 2
    state = torch.load(out, weights_only=False)
    assert state["step"] == 2 and state["sources"][0]["position"] == 4
    assert state["samples_seen"] == 4 and state["cpu_seconds"] > 0
    rest = _train(scene, out, config)  # other weights at start: the checkpoint's win
    assert rest["done"] and rest["step"] == 4
    losses = [[h["loss"] for h in r["history"]] for r in (whole, rest)]
    assert len(losses[0]) == 4
    np.testing.assert_allclose(losses[1], losses[0], rtol=1e-5)
    a = load_checkpoint(tmp_path / "whole.pt")[0].state_dict()
    b = load_checkpoint(out)[0].state_dict()
    for key, value in a.items():
        torch.testing.assert_close(b[key], value, rtol=1e-4, atol=1e-6, msg=key)


def test_a_cpu_budget_stops_the_run_and_a_resume_past_it_trains_nothing(
    scene: Path, tmp_path: Path
) -> None:
    probe = tmp_path / "probe.pt"
    _train(scene, probe, TrainConfig(steps=1000, stop_after_steps=1, **TINY))
    first_step = float(torch.load(probe, weights_only=False)["cpu_seconds"])
    budget = 3 * first_step  # a few steps; stop_after_steps=60 only guards the test
    config = TrainConfig(
        steps=1000, stop_after_steps=60, stop_after_cpu_hours=budget / 3600, **TINY
    )
    out = tmp_path / "run.pt"
    res = _train(scene, out, config)
    assert res["budget_reached"] and not res["done"] and 1 < res["step"] < 60
    state = torch.load(out, weights_only=False)
    assert state["step"] == res["step"] and state["cpu_seconds"] >= budget
    again = _train(scene, out, config)  # resumed past its budget: no step
    assert again["budget_reached"] and again["step"] == res["step"]
    assert again["history"] == res["history"]


def test_gevbev_train_passes_its_cpu_budget_on(scene: Path, tmp_path: Path) -> None:
    import argparse

    from gevbev_ros.cli_model import _cmd_train, add_train

    parser = argparse.ArgumentParser()
    add_train(parser)
    out = tmp_path / "cli.pt"
    given = ["--data", str(scene), "--out", str(out), "--steps", "1000", "--threads", "1"]
    # 1.8 CPU-s: one step or a few of the default model; --stop-after-steps only guards
    args = parser.parse_args(
        [*given, "--stop-after-cpu-hours", "0.0005", "--stop-after-steps", "50"]
    )
    assert _cmd_train(args) == 0
    state = torch.load(out, weights_only=False)
    assert state["train_config"]["stop_after_cpu_hours"] == 0.0005
    assert 1 <= state["step"] < 50 and state["cpu_seconds"] >= 1.8


def test_a_checkpoint_of_other_settings_is_refused(scene: Path, tmp_path: Path) -> None:
    out = tmp_path / "run.pt"
    _train(scene, out, TrainConfig(steps=1, **TINY))
    with pytest.raises(ConfigError, match="lr"):
        _train(scene, out, TrainConfig(steps=1, **{**TINY, "lr": 5e-4}))
    save_checkpoint(out, {"model_config": tiny_model().to_dict(), "model": {}, "stage": "two"})
    with pytest.raises(ConfigError, match="another stage"):
        _train(scene, out, TrainConfig(steps=1, **TINY))


def test_stage_one_continues_from_a_checkpoint_and_records_it(scene: Path, tmp_path: Path) -> None:
    first = tmp_path / "first.pt"
    _train(scene, first, TrainConfig(steps=1, **TINY))
    start = load_checkpoint(first)[0].state_dict()
    stage = StageOne.continue_from(first)
    for key, value in stage.model.state_dict().items():  # its weights, not fresh ones
        torch.testing.assert_close(value, start[key], rtol=0, atol=0, msg=key)
    source = FolderSource(scene, stage.model.config, seed=4, workers=0)
    out = tmp_path / "tuned.pt"
    run(stage, source, out, TrainConfig(steps=1, **TINY), log=lambda _: None)
    tuned, state = load_checkpoint(out)
    assert state["init"]["path"] == str(first) and state["init"]["step"] == 1
    assert "model" not in state["init"]  # the record, not a second copy of the weights
    changed = [k for k, v in tuned.state_dict().items() if not torch.equal(v, start[k])]
    assert changed  # trained on from there
    assert checkpoint_summary(state)["init"]["step"] == 1


@pytest.mark.parametrize("variant", ["gevbev-nofs", "evibev"])
def test_stage_one_with_fresh_heads_keeps_the_rest_and_trains_all(
    scene: Path, tmp_path: Path, variant: str
) -> None:
    first = tmp_path / "first.pt"
    _train(scene, first, TrainConfig(steps=1, **TINY))
    start = load_checkpoint(first)[0].state_dict()
    stage = StageOne.with_fresh_heads(first, variant, seed=0)
    config = stage.model.config
    assert config.variant == variant and config.road_head.variant == {"gevbev-nofs": "gevbev"}.get(
        variant, variant
    )
    assert (config.free_space is None) == (variant == "gevbev-nofs")
    heads = ("road_head.", "object_head.")
    now = stage.model.state_dict()
    for key, value in now.items():
        if not key.startswith(heads):  # backbone and detector: init's weights
            torch.testing.assert_close(value, start[key], rtol=0, atol=0, msg=key)
    assert any(
        now[k].shape != start[k].shape or not torch.equal(now[k], start[k])
        for k in now
        if k.startswith(heads) and k in start
    )  # the heads are new
    source = FolderSource(scene, config, seed=4, workers=0)
    out = tmp_path / "ablation.pt"
    run(stage, source, out, TrainConfig(steps=1, **TINY), log=lambda _: None)
    tuned, state = load_checkpoint(out)
    assert tuned.config.variant == variant
    assert state["init"]["fresh_heads"] == variant and state["init"]["path"] == str(first)
    first_layer = "backbone.voxel_encoder.mlp.0.weight"
    assert not torch.equal(tuned.state_dict()[first_layer], start[first_layer])  # all trained


def test_gevbev_train_fresh_heads_needs_stage_one_from_a_checkpoint(
    scene: Path, tmp_path: Path
) -> None:
    import argparse

    from gevbev_core.train.loop import Ranks
    from gevbev_ros.cli_model import _cmd_train, _stage, add_train

    first = tmp_path / "first.pt"
    _train(scene, first, TrainConfig(steps=1, **TINY))
    parser = argparse.ArgumentParser()
    add_train(parser)
    common = ["--data", str(scene), "--out", str(tmp_path / "x.pt"), "--fresh-heads"]
    assert _cmd_train(parser.parse_args(common)) == 2  # no --init
    assert _cmd_train(parser.parse_args([*common, "--init", str(first), "--stage", "two"])) == 2
    args = parser.parse_args([*common, "--init", str(first), "--variant", "bev"])
    stage, _, _ = _stage(args, Ranks())
    assert isinstance(stage, StageOne) and stage.fresh_heads == "bev"
    assert stage.model.config.variant == "bev"


def test_cuda_asked_for_without_a_gpu_says_so() -> None:
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(ConfigError, match=r"sees no CUDA device.*--device cpu"):
        train_device("cuda")
    assert train_device("auto").type == "cpu"
