"""Fused calibration curves of the head ablation (`gevbev train --stage heads`), one PNG.

Usage: python tools/plot_head_ablation.py [--out docs/images/head_ablation_calibration.png]
           [NAME=EVAL_JSON ...]

Each EVAL_JSON is the output of `gevbev eval --json`; default: the shipped model
(docs/results/eval.json) and the three ablation heads (docs/results/heads/*.json). Per layer:
class-balanced accuracy against uncertainty, the ideal 1 - u/2, the average offset in the
legend.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
DEFAULT = {
    "shipped gevbev": REPO / "docs" / "results" / "eval.json",
    "gevbev, fresh heads": REPO / "docs" / "results" / "heads" / "gevbev.json",
    "evibev heads": REPO / "docs" / "results" / "heads" / "evibev.json",
    "bev heads": REPO / "docs" / "results" / "heads" / "bev.json",
}


def main(argv: list[str] | None = None) -> int:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="*", help="NAME=EVAL_JSON (default: the ablation)")
    p.add_argument(
        "--out", type=Path, default=REPO / "docs" / "images" / "head_ablation_calibration.png"
    )
    args = p.parse_args(argv)
    runs = dict(r.split("=", 1) for r in args.runs) if args.runs else DEFAULT
    fig = Figure(figsize=(11, 4.6), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2)
    u = np.linspace(0, 1, 11)
    for ax, layer in zip(axes, ("road", "object"), strict=True):
        ax.plot(u, 1 - u / 2, "--", color="black", lw=1, label="ideal 1 - u/2")
        for name, path in runs.items():
            result = json.loads(Path(path).read_text())
            cal = result["calibration"][layer]
            acc = [np.nan if a is None else a for a in cal["accuracy"]]
            off = result[layer]["calibration_offset"]
            ax.plot(cal["u"], acc, "o-", ms=4, label=f"{name} (offset {off:.3f})")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("uncertainty u")
        ax.set_ylabel("class-balanced accuracy")
        ax.set_title(f"{layer}: fused calibration, 60 test frames")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
