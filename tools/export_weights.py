"""Strip a training checkpoint to the shipped weights (no optimizer, schedule or data
position): gevbev_core/weights.

Usage: python tools/export_weights.py CKPT OUT [--towns-seen N]
  e.g. python tools/export_weights.py data/ckpt/gevbev.pt gevbev_core/weights/gevbev.pt

--towns-seen: the distinct towns of a run whose checkpoint does not record them (stage-two
runs before StageTwo.record kept them); refused where the checkpoint has its own figure.
"""

import argparse
from pathlib import Path

import torch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("src", type=Path)
    parser.add_argument("dst", type=Path)
    parser.add_argument("--towns-seen", type=int)
    args = parser.parse_args()
    state = torch.load(args.src, map_location="cpu", weights_only=False)
    # The record (stage, settings, samples, towns, CPU-hours, history, init's record) stays;
    # what only resuming needs goes.
    shipped = {k: v for k, v in state.items() if k not in ("optimizer", "scheduler", "sources")}
    shipped["model"] = {
        k: v.float() if v.is_floating_point() else v for k, v in state["model"].items()
    }
    shipped["history"] = (state.get("history") or [])[-50:]
    if args.towns_seen is not None:
        if shipped.get("towns_seen") is not None:
            parser.error(f"{args.src} records towns_seen {shipped['towns_seen']} itself")
        shipped["towns_seen"] = args.towns_seen
    args.dst.parent.mkdir(parents=True, exist_ok=True)
    torch.save(shipped, args.dst)
    print(f"{args.dst}: {args.dst.stat().st_size / 1e6:.2f} MB, step {shipped['step']}")


if __name__ == "__main__":
    main()
