"""The shipped default checkpoint and loading a Perception for a node."""

from __future__ import annotations

from pathlib import Path

from gevbev_core.model.runtime import Perception

DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "gevbev_core" / "weights" / "gevbev.pt"


def load_perception(checkpoint: str, device: str = "cpu", threads: int = 0) -> Perception:
    """Perception from `checkpoint`, or the shipped weights when empty; clear error if absent."""
    path = Path(checkpoint) if checkpoint else DEFAULT_WEIGHTS
    if not path.is_file():
        raise FileNotFoundError(
            f"no model checkpoint at {path}: pass -p checkpoint:=FILE.pt or train one with "
            "`gevbev train` (README, Training)"
        )
    return Perception.from_checkpoint(path, device, threads)
