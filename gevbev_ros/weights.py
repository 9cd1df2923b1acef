"""The shipped default checkpoint and loading a Perception for a node."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from gevbev_core.model.heads.roi import RoiHead
from gevbev_core.model.runtime import Perception

DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "gevbev_core" / "weights" / "gevbev.pt"


def _path(checkpoint: str) -> Path:
    path = Path(checkpoint) if checkpoint else DEFAULT_WEIGHTS
    if not path.is_file():
        raise FileNotFoundError(
            f"no model checkpoint at {path}: pass -p checkpoint:=FILE.pt or train one with "
            "`gevbev train` (README, Training)"
        )
    return path


def load_roi_head(checkpoint: str) -> RoiHead | None:
    """The stage-two RoI head of `checkpoint` (shipped weights when empty), eval mode on the
    CPU; None when the model has no stage two."""
    from gevbev_core.model.checkpoint import load_checkpoint

    model, _ = load_checkpoint(_path(checkpoint))
    return model.roi_head.eval() if model.roi_head is not None else None


def load_perception(
    checkpoint: str,
    device: str = "cpu",
    threads: int = 0,
    head_precision: str = "fp32",
    *,
    max_keypoints: int = 0,
) -> Perception:
    """Perception from `checkpoint`, or the shipped weights when empty; clear error if absent.
    max_keypoints > 0: the stage-two keypoint cap of the RoI head (if any), else its own."""
    perception = Perception.from_checkpoint(_path(checkpoint), device, threads, head_precision)
    head = perception.model.roi_head
    if head is not None and max_keypoints > 0:
        head.config = dataclasses.replace(head.config, max_keypoints=max_keypoints)
    return perception
