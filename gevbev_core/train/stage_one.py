"""Stage one: the whole model (backbone, road and object heads, detection head) trained on
single-CAV samples, for the one training loop (gevbev_core/train/loop.py)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from gevbev_core.model.gevbev import GevBEV
from gevbev_core.train.data import TrainSample, collate

__all__ = ["StageOne"]


class StageOne:
    """The loop's Stage for the whole model `model` (see loop.Stage)."""

    name = "one"
    setup_seconds = 0.0

    def __init__(self, model: GevBEV) -> None:
        self.model = model
        self.module: nn.Module = model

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
        return {}
