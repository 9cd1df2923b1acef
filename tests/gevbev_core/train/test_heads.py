"""Head training (`gevbev train --stage heads`): fresh heads of the asked variant are trained
on the frozen rest of a checkpoint, which comes out unchanged."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from gevbev_core.errors import ConfigError
from gevbev_core.model.gevbev import GevBEV, ModelConfig
from gevbev_core.train.heads import HeadsConfig, train_heads, with_fresh_heads
from gevbev_core.train.loop import load_checkpoint, save_checkpoint

HEADS = ("road_head.", "object_head.")


def _init(tmp_path: Path, config: ModelConfig) -> tuple[Path, dict[str, torch.Tensor]]:
    torch.manual_seed(3)
    model = GevBEV(config)
    path = tmp_path / "init.pt"
    save_checkpoint(path, {"model_config": config.to_dict(), "model": model.state_dict()})
    return path, {k: v.clone() for k, v in model.state_dict().items()}


@pytest.mark.parametrize("variant", ["bev", "gevbev"])
def test_heads_train_on_a_frozen_model(scene: Path, tmp_path: Path, variant: str) -> None:
    init, before = _init(tmp_path, ModelConfig())
    out = tmp_path / "heads.pt"
    result = train_heads(
        scene, init, out, variant, HeadsConfig(steps=3, workers=0, log_every=1), log=lambda _: None
    )
    assert result["steps"] == 3 and len(result["history"]) == 3
    model, state = load_checkpoint(out)
    assert model.config.variant == variant
    assert model.road_head.config.variant == variant == model.object_head.config.variant
    assert state["heads"]["variant"] == variant and state["heads"]["init"] == str(init)
    after = model.state_dict()
    for key, value in before.items():
        if not key.startswith(HEADS):  # backbone, detection: bit for bit (BN stats too)
            assert torch.equal(after[key], value), key
    # The heads were trained: they left their fresh initialisation.
    fresh = with_fresh_heads(init, variant, HeadsConfig().seed)[0].state_dict()
    weights = [k for k in after if k.startswith(HEADS) and k.endswith("weight")]
    assert weights and any(not torch.equal(fresh[k], after[k]) for k in weights)


def test_heads_refuse_unknown_variants_and_models_without_free_space(
    scene: Path, tmp_path: Path
) -> None:
    init, _ = _init(tmp_path, ModelConfig())
    with pytest.raises(ConfigError, match="variant"):
        train_heads(scene, init, tmp_path / "x.pt", "gevbev-nofs", HeadsConfig(steps=1))
    nofs, _ = _init(tmp_path, dataclasses.replace(ModelConfig(), variant="gevbev-nofs"))
    with pytest.raises(ConfigError, match="free-space"):
        train_heads(scene, nofs, tmp_path / "y.pt", "gevbev", HeadsConfig(steps=1))
    assert not (tmp_path / "x.pt").exists() and not (tmp_path / "y.pt").exists()
