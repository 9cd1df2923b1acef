"""The training loop: AdamW, multistep schedule, KL annealing, resumable checkpoints."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from gevbev_core.errors import ConfigError
from gevbev_core.model.gevbev import GevBEV, ModelConfig
from gevbev_core.train.data import Item, TrainSample, collate, list_items, load_item

__all__ = [
    "OptimSettings",
    "TrainConfig",
    "TrainItems",
    "adamw_multistep",
    "load_checkpoint",
    "save_checkpoint",
    "train",
    "train_device",
]


@dataclass(frozen=True, kw_only=True)
class OptimSettings:
    """What every training stage shares: AdamW (paper: lr 1e-3, weight decay 0.01, betas
    (0.95, 0.999)), lr x gamma at the milestone fractions of the run, the seed and the torch
    CPU threads."""

    lr: float = 1e-3
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.95, 0.999)
    milestones: tuple[float, ...] = (0.4, 0.9)
    gamma: float = 0.1
    seed: int = 0
    threads: int = 2


@dataclass(frozen=True, kw_only=True)
class TrainConfig(OptimSettings):
    """Stage one (paper: lr x 0.1 at epochs 20 and 45 of 50 -> milestones 0.4 and 0.9).

    annealing_epochs: KL weight lambda_t = min(1, epoch / annealing_epochs); None = epochs
    (the paper anneals over its whole 50-epoch run). max_steps caps the run (0: no cap).
    """

    epochs: int = 10
    batch_size: int = 2
    annealing_epochs: float | None = None
    workers: int = 1
    max_steps: int = 0
    log_every: int = 20
    checkpoint_every: int = 200
    device: str = "auto"

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0 or self.workers < 0:
            raise ConfigError("TrainConfig: need epochs >= 1, batch_size >= 1, lr > 0")


class TrainItems(Dataset[TrainSample]):
    """The (frame, CAV) items as augmented training samples; set `epoch` before each pass
    (the augmentation of item i is seeded by (seed, epoch, i))."""

    def __init__(self, items: list[Item], model: ModelConfig, seed: int) -> None:
        self.items, self.model, self.seed, self.epoch = items, model, seed, 0

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> TrainSample:
        rng = np.random.default_rng([self.seed, self.epoch, i])
        return load_item(self.items[i], self.model, rng, augment=True)


def adamw_multistep(
    params: Iterable[torch.nn.Parameter], config: OptimSettings, total_steps: int
) -> tuple[torch.optim.AdamW, torch.optim.lr_scheduler.MultiStepLR]:
    """AdamW over params (config's lr, weight decay, betas) and lr x gamma at the milestone
    fractions of total_steps: the optimisation of every training stage."""
    optimizer = torch.optim.AdamW(
        params, lr=config.lr, betas=config.betas, weight_decay=config.weight_decay
    )
    bounds = [int(m * total_steps) for m in config.milestones]
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, bounds, gamma=config.gamma)
    return optimizer, scheduler


def train_device(name: str) -> torch.device:
    """torch device of a config's device name: "auto" is CUDA when present, else the CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Atomic: written next to `path`, then renamed over it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def load_checkpoint(
    path: Path, device: str | torch.device = "cpu"
) -> tuple[GevBEV, dict[str, Any]]:
    """The model (eval mode) and the raw checkpoint dictionary."""
    if not Path(path).is_file():
        raise ConfigError(f"{path}: checkpoint not found")
    state = torch.load(path, map_location=device, weights_only=False)
    if not isinstance(state, dict) or "model_config" not in state or "model" not in state:
        raise ConfigError(f"{path}: not a gevbev checkpoint (no model_config / model)")
    model = GevBEV(ModelConfig.from_dict(state["model_config"], source=str(path)))
    model.load_state_dict(state["model"])
    return model.to(device).eval(), state


def train(
    data: Path,
    out: Path,
    model_config: ModelConfig,
    config: TrainConfig,
    *,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train on every (frame, CAV) of the scenarios under `data`; checkpoint to `out`.

    Resumes from `out` when it exists (same model config required). Returns the history.
    """
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    device = train_device(config.device)
    items = list_items(data)
    dataset = TrainItems(items, model_config, config.seed)
    steps_per_epoch = math.ceil(len(items) / config.batch_size)
    total_steps = steps_per_epoch * config.epochs
    if config.max_steps:
        total_steps = min(total_steps, config.max_steps)
    model = GevBEV(model_config).to(device)
    optimizer, scheduler = adamw_multistep(model.parameters(), config, total_steps)
    step, history = 0, []
    if out.exists():
        _, state = load_checkpoint(out, device)
        if state["model_config"] != model_config.to_dict():
            raise ConfigError(f"{out}: exists with another model configuration; move it away")
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        step, history = int(state["step"]), list(state["history"])
        log(f"resuming {out} at step {step}/{total_steps}")
    annealing = config.annealing_epochs or float(config.epochs)
    generator = torch.Generator().manual_seed(config.seed)

    def checkpoint() -> None:
        save_checkpoint(
            out,
            {
                "model_config": model_config.to_dict(),
                "train_config": dataclasses.asdict(config),
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "step": step,
                "history": history,
                "items": len(items),
            },
        )

    log(
        f"training {model_config.variant} on {len(items)} samples from {data}: "
        f"{total_steps} steps ({steps_per_epoch} per epoch, batch {config.batch_size}), "
        f"device {device}"
    )
    model.train()
    started, window = time.monotonic(), time.monotonic()
    done_at_start, count = step, 0
    sums: dict[str, float] = {}
    while step < total_steps:
        epoch_index = step // steps_per_epoch
        dataset.epoch = epoch_index
        order = torch.Generator().manual_seed(config.seed * 1000 + epoch_index)
        loader = DataLoader(
            dataset,
            batch_size=config.batch_size,
            shuffle=True,
            generator=order,
            num_workers=config.workers,
            collate_fn=list,
            persistent_workers=False,
        )
        skip = step - epoch_index * steps_per_epoch  # resume inside an epoch
        for k, batch in enumerate(loader):
            if k < skip:
                continue
            if step >= total_steps:
                break
            points, targets = collate(batch, device)
            epoch = step / steps_per_epoch
            out_ = model(points)
            loss, terms = model.loss(
                out_, targets, epoch=epoch, annealing_epochs=annealing, generator=generator
            )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            optimizer.step()
            scheduler.step()
            step += 1
            for key, value in terms.items():
                if not math.isnan(value):
                    sums[key] = sums.get(key, 0.0) + value
            count += 1
            if step % config.log_every == 0 or step == total_steps:
                now = time.monotonic()
                rate = (step - done_at_start) / (now - started)
                mean = {key: v / count for key, v in sums.items()}
                history.append({"step": step, "epoch": round(epoch, 3), **mean})
                eta = (total_steps - step) / rate if rate > 0 else float("inf")
                log(
                    f"step {step}/{total_steps} epoch {epoch:.2f} lr "
                    f"{scheduler.get_last_lr()[0]:.1e} loss {mean['loss']:.3f} (road "
                    f"{mean['road']:.3f} acc {mean.get('road_acc', float('nan')):.2f}, object "
                    f"{mean['object']:.3f} acc {mean.get('object_acc', float('nan')):.2f}, det "
                    f"{mean['det']:.3f}) {rate:.2f} steps/s, "
                    f"{(now - window) / max(count, 1):.2f} s/step, ETA {eta / 60:.0f} min"
                )
                sums, count, window = {}, 0, now
            if step % config.checkpoint_every == 0:
                checkpoint()
    checkpoint()
    log(f"done: {step} steps in {(time.monotonic() - started) / 60:.1f} min -> {out}")
    return {"steps": step, "history": history}
