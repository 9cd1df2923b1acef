"""Map-head training: fresh road and object distribution heads on a frozen, trained model.

The backbone, the detection head and stage two of `init` stay as they are (eval mode, no
gradient); only the two distribution heads are trained, from scratch, as the variant asks
(gevbev, evibev or bev). This is the paper's ablation of the head (Gaussian spread, EDL loss)
on one shared backbone, and the way to refit the map heads without touching detection.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from gevbev_core.errors import ConfigError
from gevbev_core.model.gevbev import GevBEV
from gevbev_core.train.data import collate, list_items
from gevbev_core.train.loop import (
    OptimSettings,
    TrainItems,
    adamw_multistep,
    load_checkpoint,
    save_checkpoint,
    train_device,
)

__all__ = ["HEAD_VARIANTS", "HeadsConfig", "train_heads", "with_fresh_heads"]

HEAD_VARIANTS = ("gevbev", "evibev", "bev")


@dataclass(frozen=True, kw_only=True)
class HeadsConfig(OptimSettings):
    """steps of batch_size samples; AdamW as the main training; lr x gamma at the milestone
    fractions; the KL weight (evidential variants) rises linearly from 0 to 1 over the run;
    the road and object losses are weighted by the model's ModelConfig.weights."""

    steps: int = 600
    batch_size: int = 2
    milestones: tuple[float, ...] = (0.6, 0.9)
    workers: int = 1
    log_every: int = 50
    device: str = "auto"

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.lr <= 0 or self.workers < 0:
            raise ConfigError("HeadsConfig: need steps >= 1, batch_size >= 1, lr > 0")


def with_fresh_heads(init: Path, variant: str, seed: int) -> tuple[GevBEV, dict[str, Any]]:
    """The model of checkpoint `init` with new, untrained `variant` heads (torch seed `seed`)
    and init's raw checkpoint dictionary."""
    if variant not in HEAD_VARIANTS:
        raise ConfigError(f"train heads: variant must be one of {HEAD_VARIANTS}, got {variant!r}")
    trained, state = load_checkpoint(init)
    if trained.config.free_space is None:
        raise ConfigError(
            f"{init}: was trained without free-space points (gevbev-nofs); its backbone "
            "cannot serve these heads, which are trained with them"
        )
    config = dataclasses.replace(trained.config, variant=variant)  # type: ignore[arg-type]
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


def train_heads(
    data: Path,
    init: Path,
    out: Path,
    variant: str,
    config: HeadsConfig,
    *,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train fresh `variant` road and object heads on the frozen rest of checkpoint `init`
    with the (frame, CAV) samples under `data`; write the whole model to `out`.
    Returns {"steps", "history", "seconds"}."""
    torch.set_num_threads(config.threads)
    device = train_device(config.device)
    model, init_state = with_fresh_heads(init, variant, config.seed)
    model = model.to(device)
    heads = [model.road_head, model.object_head]
    params = [p for h in heads for p in h.parameters()]
    for p in model.parameters():
        p.requires_grad_(False)
    for p in params:
        p.requires_grad_(True)
    optimizer, scheduler = adamw_multistep(params, config, config.steps)
    items = list_items(data)
    dataset = TrainItems(items, model.config, config.seed)
    model.eval()
    for h in heads:
        h.train()
    log(
        f"training {variant} heads on the frozen {init} with {len(items)} samples from "
        f"{data}: {config.steps} steps of {config.batch_size}"
    )
    history: list[dict[str, float]] = []
    sums: dict[str, float] = {}
    step, count, start = 0, 0, time.monotonic()
    while step < config.steps:
        dataset.epoch += 1
        loader = DataLoader(
            dataset,
            batch_size=config.batch_size,
            shuffle=True,
            generator=torch.Generator().manual_seed(config.seed * 1000 + dataset.epoch),
            num_workers=config.workers,
            collate_fn=list,
        )
        for batch in loader:
            if step >= config.steps:
                break
            points, targets = collate(batch, device)
            with torch.no_grad():
                p2 = model.backbone(points).p2
            # lambda_t = min(1, epoch / annealing) with epoch = step / steps: 0 -> 1.
            anneal = {"epoch": step / config.steps, "annealing_epochs": 1.0}
            road, road_terms = model.road_head.loss(
                model.road_head(p2),
                targets.road_xy,
                targets.road_labels,
                targets.road_batch,
                **anneal,
            )
            obj, obj_terms = model.object_head.loss(
                model.object_head(p2),
                targets.object_xy,
                targets.object_labels,
                targets.object_batch,
                **anneal,
            )
            w_road, w_obj, _ = model.config.weights
            loss = w_road * road + w_obj * obj
            optimizer.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            torch.nn.utils.clip_grad_norm_(params, 10.0)
            optimizer.step()
            scheduler.step()
            step += 1
            terms = {
                "road": road_terms["loss"],
                "road_acc": road_terms["accuracy"],
                "object": obj_terms["loss"],
                "object_acc": obj_terms["accuracy"],
            }
            for k, v in terms.items():
                if not math.isnan(v):
                    sums[k] = sums.get(k, 0.0) + v
            count += 1
            if step % config.log_every == 0 or step == config.steps:
                mean = {k: v / count for k, v in sums.items()}
                history.append({"step": step, **mean})
                rate = step / (time.monotonic() - start)
                log(
                    f"step {step}/{config.steps} lr {scheduler.get_last_lr()[0]:.1e} road "
                    f"{mean.get('road', np.nan):.3f} acc {mean.get('road_acc', np.nan):.3f}, "
                    f"object {mean.get('object', np.nan):.3f} acc "
                    f"{mean.get('object_acc', np.nan):.3f}; {rate:.2f} steps/s, "
                    f"ETA {(config.steps - step) / rate / 60:.1f} min"
                )
                sums, count = {}, 0
    seconds = time.monotonic() - start
    model.eval()
    save_checkpoint(
        out,
        {
            "model_config": model.config.to_dict(),
            "model": model.state_dict(),
            # The frozen parts' own records, so the file tells how they were trained.
            **{
                k: init_state.get(k)
                for k in ("train_config", "step", "items", "history", "stage_two")
            },
            "heads": {
                "init": str(init),
                "variant": variant,
                "config": dataclasses.asdict(config),
                "history": history,
                "seconds": seconds,
            },
        },
    )
    log(f"heads done: {config.steps} steps in {seconds / 60:.1f} min -> {out}")
    return {"steps": config.steps, "history": history, "seconds": seconds}
