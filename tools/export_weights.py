"""Strip a training checkpoint to the shipped weights (no optimizer state): gevbev_core/weights.

Usage: python tools/export_weights.py data/ckpt/gevbev.pt gevbev_core/weights/gevbev.pt
"""

import sys
from pathlib import Path

import torch


def main() -> None:
    src, dst = Path(sys.argv[1]), Path(sys.argv[2])
    state = torch.load(src, map_location="cpu", weights_only=False)
    shipped = {
        "model_config": state["model_config"],
        "model": {k: v.float() if v.is_floating_point() else v for k, v in state["model"].items()},
        "train_config": state.get("train_config"),
        "step": state.get("step"),
        "items": state.get("items"),
        "history": (state.get("history") or [])[-50:],
        "stage_two": state.get("stage_two"),
    }
    dst.parent.mkdir(parents=True, exist_ok=True)
    torch.save(shipped, dst)
    print(f"{dst}: {dst.stat().st_size / 1e6:.2f} MB, step {shipped['step']}")


if __name__ == "__main__":
    main()
