"""Head training (`gevbev train --stage heads`): fresh heads of the asked variant are trained
on the frozen rest of a checkpoint, which comes out unchanged."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from gevbev_core.errors import ConfigError
from gevbev_core.model.checkpoint import load_checkpoint, save_checkpoint
from gevbev_core.model.gevbev import GevBEV, ModelConfig
from gevbev_core.train.heads import HeadsStage, with_fresh_heads
from gevbev_core.train.loop import TrainConfig, run
from gevbev_core.train.source import FolderSource
from tests.gevbev_core.train.tiny import tiny_model

HEADS = ("road_head.", "object_head.")


def _init(tmp_path: Path, config: ModelConfig) -> tuple[Path, dict[str, torch.Tensor]]:
    torch.manual_seed(3)
    model = GevBEV(config)
    path = tmp_path / "init.pt"
    save_checkpoint(path, {"model_config": config.to_dict(), "model": model.state_dict()})
    return path, {k: v.clone() for k, v in model.state_dict().items()}


@pytest.mark.parametrize("variant", ["bev", "gevbev"])
def test_heads_train_on_a_frozen_model(scene: Path, tmp_path: Path, variant: str) -> None:
    init, before = _init(tmp_path, tiny_model())
    out = tmp_path / "heads.pt"
    stage = HeadsStage(init, variant, seed=0)
    source = FolderSource(scene, stage.model.config, workers=0)
    config = TrainConfig(steps=3, threads=1, log_every=1)
    result = run(stage, source, out, config, log=lambda _: None)
    assert result["step"] == 3 and len(result["history"]) == 3
    model, state = load_checkpoint(out)
    assert model.config.variant == variant
    assert model.road_head.config.variant == variant == model.object_head.config.variant
    assert state["stage"] == "heads" and state["heads"]["variant"] == variant
    assert state["init"]["path"] == str(init)
    after = model.state_dict()
    for key, value in before.items():
        if not key.startswith(HEADS):  # backbone, detection: bit for bit (BN stats too)
            assert torch.equal(after[key], value), key
    # The heads were trained: they left their fresh initialisation.
    fresh = with_fresh_heads(init, variant, 0)[0].state_dict()
    weights = [k for k in after if k.startswith(HEADS) and k.endswith("weight")]
    assert weights and any(not torch.equal(fresh[k], after[k]) for k in weights)


def test_heads_refuse_unknown_variants_and_models_without_free_space(tmp_path: Path) -> None:
    init, _ = _init(tmp_path, tiny_model())
    with pytest.raises(ConfigError, match="variant"):
        HeadsStage(init, "gevbev-nofs", seed=0)
    nofs, _ = _init(tmp_path, dataclasses.replace(tiny_model(), variant="gevbev-nofs"))
    with pytest.raises(ConfigError, match="free-space"):
        HeadsStage(nofs, "gevbev", seed=0)
