"""Map-head training: fresh road and object distribution heads on a frozen, trained model.

The backbone, the detection head and stage two of `init` stay as they are (eval mode, no
gradient); only the two distribution heads are trained, from scratch, as the variant asks
(gevbev, evibev or bev). This is the paper's ablation of the head (Gaussian spread, EDL loss)
on one shared backbone, and the way to refit the map heads without touching detection.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from gevbev_core.data.augment import FreeSpaceConfig
from gevbev_core.errors import ConfigError
from gevbev_core.model.checkpoint import load_checkpoint, run_record
from gevbev_core.model.gevbev import VARIANTS, GevBEV
from gevbev_core.model.heads.dist import DistOutput, DistributionHead
from gevbev_core.model.sparse.compress import Sparse2D
from gevbev_core.train.data import TrainSample, collate

__all__ = ["HEADS_DEFAULTS", "HEAD_VARIANTS", "HeadsStage", "with_fresh_heads"]

#: TrainConfig of `gevbev train --stage heads` unless given.
HEADS_DEFAULTS: dict[str, Any] = {"steps": 600, "milestones": (0.6, 0.9), "log_every": 50}

HEAD_VARIANTS = ("gevbev", "evibev", "bev")


def with_fresh_heads(
    init: Path, variant: str, seed: int, *, frozen_rest: bool = True
) -> tuple[GevBEV, dict[str, Any]]:
    """The model of checkpoint `init` with new, untrained `variant` road and object heads
    (torch seed `seed`) and init's raw checkpoint dictionary. frozen_rest (the heads stage):
    the rest stays as trained, so the variant must keep init's input (free-space points);
    otherwise (stage one trains everything) any variant, gevbev-nofs included."""
    allowed = HEAD_VARIANTS if frozen_rest else VARIANTS
    if variant not in allowed:
        raise ConfigError(f"fresh heads: variant must be one of {allowed}, got {variant!r}")
    trained, state = load_checkpoint(init)
    if frozen_rest and trained.config.free_space is None:
        raise ConfigError(
            f"{init}: was trained without free-space points (gevbev-nofs); its backbone "
            "cannot serve these heads, which are trained with them"
        )
    config = dataclasses.replace(
        trained.config,
        variant=variant,  # type: ignore[arg-type]
        free_space=trained.config.free_space or FreeSpaceConfig(),
    )  # gevbev-nofs drops free space in ModelConfig; the others use init's or the default
    torch.manual_seed(seed)
    model = GevBEV(config)
    kept = {
        k: v
        for k, v in trained.state_dict().items()
        if not k.startswith(("road_head.", "object_head."))
    }
    missing, unexpected = model.load_state_dict(kept, strict=False)
    if unexpected or any(not k.startswith(("road_head.", "object_head.")) for k in missing):
        raise ConfigError(f"{init}: does not match the model ({unexpected, missing})")
    return model, state


class _Heads(nn.Module):
    """The road and object heads as one module: forward(p2) -> (road, object) outputs."""

    def __init__(self, road: DistributionHead, obj: DistributionHead) -> None:
        super().__init__()
        self.road, self.object = road, obj

    def forward(self, p2: Sparse2D) -> tuple[DistOutput, DistOutput]:
        if self.object.expansion is not self.road.expansion:
            return self.road(p2), self.object(p2)
        expanded = self.road.expand(p2)  # shared (ModelConfig.shared_expansion): once
        return self.road.predict(expanded), self.object.predict(expanded)


class HeadsStage:
    """The loop's Stage (loop.Stage) training fresh `variant` road and object heads on the
    frozen rest of checkpoint `init` (eval mode, no gradient)."""

    name = "heads"
    setup_seconds = 0.0

    def __init__(self, init: Path, variant: str, seed: int) -> None:
        self.model, init_state = with_fresh_heads(init, variant, seed)
        self.module: nn.Module = _Heads(self.model.road_head, self.model.object_head)
        for p in self.model.parameters():
            p.requires_grad_(False)
        for p in self.module.parameters():
            p.requires_grad_(True)
        self.init, self.variant = init, variant
        self.init_record = run_record(init_state)

    def prepare(self) -> None:
        self.model.eval()
        self.module.train()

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
        with torch.no_grad():
            p2 = self.model.backbone(points).p2
        road_out, obj_out = net(p2)
        anneal = {"epoch": kl_weight, "annealing_epochs": 1.0}  # lambda_t = kl_weight
        road, road_terms = self.model.road_head.loss(
            road_out, targets.road_xy, targets.road_labels, targets.road_batch, **anneal
        )
        obj, obj_terms = self.model.object_head.loss(
            obj_out, targets.object_xy, targets.object_labels, targets.object_batch, **anneal
        )
        w_road, w_obj, _ = self.model.config.weights
        terms = {
            "road": road_terms["loss"],
            "road_acc": road_terms["accuracy"],
            "object": obj_terms["loss"],
            "object_acc": obj_terms["accuracy"],
        }
        return w_road * road + w_obj * obj, terms

    def summary(self, m: dict[str, float]) -> str:
        return (
            f"road {m['road']:.3f} acc {m['road_acc']:.2f}, object {m['object']:.3f} acc "
            f"{m['object_acc']:.2f}"
        )

    def record(self) -> dict[str, Any]:
        return {
            "heads": {"variant": self.variant},
            "init": {**self.init_record, "path": str(self.init)},
        }
