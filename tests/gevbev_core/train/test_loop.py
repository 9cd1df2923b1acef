"""Training: a few steps lower the loss on a fixed batch; checkpoints reload to identical outputs;
the training loop resumes where it stopped."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from gevbev_core.model.gevbev import GevBEV, ModelConfig
from gevbev_core.train.data import collate, list_items, load_item
from gevbev_core.train.loop import TrainConfig, load_checkpoint, save_checkpoint, train


def _loss(model: GevBEV, points, targets) -> float:
    torch.manual_seed(123)  # the same centre dropout every time
    out = model(points)
    loss, _ = model.loss(
        out, targets, epoch=0.0, annealing_epochs=1.0, generator=torch.Generator().manual_seed(5)
    )
    return float(loss.detach())


def test_training_steps_lower_the_loss_on_a_fixed_batch(scene: Path) -> None:
    torch.manual_seed(0)
    config = ModelConfig()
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


def test_training_resumes_from_its_checkpoint(scene: Path, tmp_path: Path) -> None:
    out = tmp_path / "run.pt"
    cfg = TrainConfig(epochs=1, max_steps=1, batch_size=2, workers=0, log_every=1, threads=1)
    train(scene, out, ModelConfig(), cfg, log=lambda _: None)
    assert torch.load(out, weights_only=False)["step"] == 1
    logs: list[str] = []
    cfg2 = TrainConfig(epochs=1, max_steps=2, batch_size=1, workers=0, log_every=1, threads=1)
    train(scene, out, ModelConfig(), cfg2, log=logs.append)
    assert any("resuming" in line and "at step 1" in line for line in logs)
    assert torch.load(out, weights_only=False)["step"] == 2
