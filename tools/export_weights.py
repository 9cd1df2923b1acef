"""Strip a training checkpoint to the shipped weights (no optimizer, schedule or data
position): gevbev_core/weights.

Usage: python tools/export_weights.py data/ckpt/gevbev.pt gevbev_core/weights/gevbev.pt
"""

import sys
from pathlib import Path

import torch


def main() -> None:
    src, dst = Path(sys.argv[1]), Path(sys.argv[2])
    state = torch.load(src, map_location="cpu", weights_only=False)
    # The record (stage, settings, samples, towns, CPU-hours, history, init's record) stays;
    # what only resuming needs goes.
    shipped = {k: v for k, v in state.items() if k not in ("optimizer", "scheduler", "sources")}
    shipped["model"] = {
        k: v.float() if v.is_floating_point() else v for k, v in state["model"].items()
    }
    shipped["history"] = (state.get("history") or [])[-50:]
    dst.parent.mkdir(parents=True, exist_ok=True)
    torch.save(shipped, dst)
    print(f"{dst}: {dst.stat().st_size / 1e6:.2f} MB, step {shipped['step']}")


if __name__ == "__main__":
    main()
