"""Stage one: the whole model (backbone, road and object heads, detection head) trained on
single-CAV samples, for the one training loop (gevbev_core/train/loop.py); from fresh weights
or from a trained checkpoint's (continue_from: fine-tuning, e.g. on another sensor model;
with_fresh_heads: its backbone and detector with new map heads of any variant, the start of
the ablation at equal budget)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from gevbev_core.model.checkpoint import load_checkpoint, run_record
from gevbev_core.model.gevbev import GevBEV
from gevbev_core.train.data import TrainSample, collate

__all__ = ["StageOne"]


class StageOne:
    """The loop's Stage for the whole model `model` (see loop.Stage)."""

    name = "one"
    setup_seconds = 0.0

    def __init__(
        self,
        model: GevBEV,
        init: tuple[Path, dict[str, Any]] | None = None,
        fresh_heads: str | None = None,
    ) -> None:
        self.model = model
        self.module: nn.Module = model
        self.init = init  # (path, record) of the checkpoint it started from
        self.fresh_heads = fresh_heads  # the variant of new map heads put on init's model

    @staticmethod
    def continue_from(path: Path) -> StageOne:
        """Stage one starting from checkpoint `path`'s weights and model (its network and
        variant); a stage-two RoI head in it is kept as it is (stage one gives it no
        gradient: retrain it with --stage two on the result)."""
        model, state = load_checkpoint(path)
        return StageOne(model, (path, run_record(state)))

    @staticmethod
    def with_fresh_heads(path: Path, variant: str, seed: int) -> StageOne:
        """Stage one starting from checkpoint `path`'s backbone, detection head and RoI head,
        with new, untrained `variant` road and object heads (gevbev-nofs: no free-space
        points from here on); everything is trained."""
        from gevbev_core.train.heads import with_fresh_heads

        model, state = with_fresh_heads(path, variant, seed, frozen_rest=False)
        return StageOne(model, (path, run_record(state)), fresh_heads=variant)

    def prepare(self) -> None:
        self.model.train()

    def loss(
        self,
        net: nn.Module,
        batch: list[TrainSample],
        *,
        kl_weight: float,
        generator: torch.Generator,
        rng: np.random.Generator,
        device: torch.device,
    ) -> tuple[Tensor, dict[str, float]]:
        points, targets = collate(batch, device)
        # The heads' lambda_t = min(1, epoch / annealing): epoch = lambda, annealing = 1.
        return self.model.loss(
            net(points), targets, epoch=kl_weight, annealing_epochs=1.0, generator=generator
        )

    def summary(self, m: dict[str, float]) -> str:
        return (
            f"road {m['road']:.3f} acc {m['road_acc']:.2f}, object {m['object']:.3f} acc "
            f"{m['object_acc']:.2f}, det {m['det']:.3f}"
        )

    def record(self) -> dict[str, Any]:
        if self.init is None:
            return {}
        init = {**self.init[1], "path": str(self.init[0])}
        if self.fresh_heads is not None:
            init["fresh_heads"] = self.fresh_heads
        return {"init": init}
