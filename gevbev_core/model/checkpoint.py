"""Checkpoint I/O: what inference needs to load a trained model, without the training code.

A checkpoint is a torch file holding a dictionary with at least `model_config`
(ModelConfig.to_dict()) and `model` (the state dict). Training adds its record (stage,
train_config, step, samples_seen, cpu_seconds, towns_seen, history, and for resuming the
optimizer, schedule and data-source states; gevbev_core/train/loop.py).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from gevbev_core.errors import ConfigError
from gevbev_core.model.gevbev import GevBEV, ModelConfig

__all__ = [
    "checkpoint_summary",
    "load_checkpoint",
    "read_checkpoint",
    "run_record",
    "save_checkpoint",
]

#: Checkpoint entries that are weights or optimiser state, not the record of a run.
WEIGHT_KEYS = ("model", "optimizer", "scheduler", "sources")


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Atomic: written next to `path`, then renamed over it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def read_checkpoint(path: Path, device: str | torch.device = "cpu") -> dict[str, Any]:
    """The raw checkpoint dictionary of `path`; ConfigError naming the file when it is
    missing or not a gevbev checkpoint."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: checkpoint not found")
    try:
        state = torch.load(path, map_location=device, weights_only=False)
    except (RuntimeError, EOFError, OSError, ValueError) as exc:
        raise ConfigError(f"{path}: not a readable torch checkpoint ({exc})") from exc
    if not isinstance(state, dict) or "model_config" not in state or "model" not in state:
        raise ConfigError(f"{path}: not a gevbev checkpoint (no model_config / model)")
    return state


def load_checkpoint(
    path: Path, device: str | torch.device = "cpu"
) -> tuple[GevBEV, dict[str, Any]]:
    """The model (eval mode, on `device`) and the raw checkpoint dictionary."""
    state = read_checkpoint(path, device)
    model = GevBEV(ModelConfig.from_dict(state["model_config"], source=str(path)))
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as exc:
        raise ConfigError(f"{path}: weights do not match its model_config ({exc})") from exc
    return model.to(device).eval(), state


def run_record(state: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint's record of how it was trained (everything but WEIGHT_KEYS): what a
    run built on it keeps as its `init`."""
    return {k: v for k, v in state.items() if k not in WEIGHT_KEYS}


def checkpoint_summary(state: dict[str, Any]) -> dict[str, Any]:
    """How the checkpoint's model was trained, as far as it says: stage, variant,
    steps, samples seen, distinct towns seen, CPU-hours, and the same for the stage it was
    built on (`init`). Missing figures are None (older checkpoints did not record them)."""
    cfg = state.get("model_config", {})
    cpu = state.get("cpu_seconds")
    samples = state.get("samples_seen")
    batch = (state.get("train_config") or {}).get("batch_size")
    if samples is None and state.get("step") is not None and batch is not None:
        samples = int(state["step"]) * int(batch)  # before samples_seen was recorded
    out: dict[str, Any] = {
        "stage": state.get("stage"),
        "variant": cfg.get("variant"),
        "step": state.get("step"),
        "samples_seen": samples,
        "towns_seen": state.get("towns_seen"),
        "cpu_hours": None if cpu is None else round(cpu / 3600, 3),
        "data": state.get("data"),
    }
    if isinstance(state.get("init"), dict):
        out["init"] = checkpoint_summary(state["init"])
    return out
