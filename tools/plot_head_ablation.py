"""Fused calibration curves of the head ablation (`gevbev train --stage heads`), one PNG.

Usage: python tools/plot_head_ablation.py [--out docs/images/head_ablation_calibration.png]
           NAME=EVAL_JSON ...

Each EVAL_JSON is the output of `gevbev eval --json` (of the validate split: the ablation is a
decision), e.g. "shipped gevbev=docs/results/validate/eval.json" and one per head checkpoint
of `gevbev train --stage heads`. Per layer: class-balanced accuracy against uncertainty, the
ideal 1 - u/2, the average offset in the legend.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def main(argv: list[str] | None = None) -> int:
    import sys

    sys.path.insert(0, str(REPO))
    from gevbev_core.eval.plots import plot_calibration_results

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", help="NAME=EVAL_JSON, one per run to plot")
    p.add_argument(
        "--out", type=Path, default=REPO / "docs" / "images" / "head_ablation_calibration.png"
    )
    args = p.parse_args(argv)
    runs = dict(r.split("=", 1) for r in args.runs)
    results = {name: json.loads(Path(path).read_text()) for name, path in runs.items()}
    print(plot_calibration_results(results, args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
