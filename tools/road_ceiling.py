"""Where the road map errs, and what a per-cell rule could do on the same cells.

Usage: python tools/road_ceiling.py [--data data/synth/validate] [--every 5] [--frames 12]
           [--ckpt CKPT] [--json docs/results/road_ceiling.json]

An analysis tool, on the validate split by default (the test split is for final tables).
On every `every`-th frame (at most `frames`), 0.4 m grid over +-50 m, road-valid cells:
1. the model's road accuracy (p_fg > p_bg) on observed cells, ego-only and fused, split by
   what the cell holds: ground points (z < -1.6 m in the ego's sensor frame), only other
   points (cars, poles, walls), no point;
2. the best per-cell rule on the ego's cells with ground points: "road" when the mean ground
   height is below -1.825 m (road surface -1.90, curbed surfaces -1.75), else by the best
   mean-intensity threshold of the cell's range band (chosen on the evaluated cells themselves,
   so an upper bound of what a local rule can do).
Prints and writes the counts and accuracies (%).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parent.parent
GROUND_Z = -1.6
ROAD_HEIGHT_SPLIT = -1.825
BANDS = ((0, 5), (5, 10), (10, 15), (15, 20), (20, 30), (30, 50), (50, 80))


def main(argv: list[str] | None = None) -> int:
    sys.path.insert(0, str(REPO))
    from gevbev_core.data.sample import CropRange, build_sample
    from gevbev_core.eval.frame import frame_context
    from gevbev_core.eval.run import frame_list, predict_frame
    from gevbev_core.model.checkpoint import load_checkpoint
    from gevbev_core.model.heads.targets import raster_lookup
    from gevbev_ros.weights import DEFAULT_WEIGHTS

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", type=Path, default=REPO / "data" / "synth" / "validate")
    p.add_argument("--every", type=int, default=5)
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--ckpt", type=Path, default=DEFAULT_WEIGHTS)
    p.add_argument("--json", type=Path, default=REPO / "docs" / "results" / "road_ceiling.json")
    args = p.parse_args(argv)
    torch.set_num_threads(2)
    model, _ = load_checkpoint(args.ckpt)
    frames = frame_list(args.data)[:: args.every][: args.frames]
    model_counts: dict[str, dict[str, list[int]]] = {}
    rule_rows = []
    for _, scenario, fi in frames:
        frame = scenario.read_frame(fi)
        preds = predict_frame(model, frame)
        maps = frame_context(frame, preds, 0.4, CropRange(), None).maps((0.0, 0.0), None)
        grid = maps.grid
        for kind in ("ego_only", "fused"):
            own = maps.cav_index == 0 if kind == "ego_only" else np.ones(len(maps.points), bool)
            pts = maps.points[own]
            cell = grid.cell_of(pts[:, :2].astype(np.float64))[0]
            ok = cell >= 0
            hit = np.zeros(grid.num_cells, bool)
            hit[cell[ok]] = True
            ground = np.zeros(grid.num_cells, bool)
            ground[cell[ok & (pts[:, 2] < GROUND_Z)]] = True
            road = maps.maps(kind).road
            obs = road.observed & maps.road_valid
            right = road.positive == maps.road_gt
            for name, mask in (
                ("ground points", obs & ground),
                ("other points only", obs & hit & ~ground),
                ("no points", obs & ~hit),
            ):
                c = model_counts.setdefault(kind, {}).setdefault(name, [0, 0])
                c[0] += int(mask.sum())
                c[1] += int((mask & right).sum())
        # The per-cell rule, on the ego's own sensor frame and points.
        sample = build_sample(frame, crop=CropRange())
        own = sample.cav_index == 0
        pts, inten = sample.points[own], sample.intensity[own]
        cell = grid.cell_of(pts[:, :2].astype(np.float64))[0]
        g = (cell >= 0) & (pts[:, 2] < GROUND_Z) & (inten >= 0)
        n = np.bincount(cell[g], minlength=grid.num_cells)
        z = np.bincount(cell[g], weights=pts[g, 2], minlength=grid.num_cells)
        i = np.bincount(cell[g], weights=inten[g], minlength=grid.num_cells)
        if sample.road is None:
            raise SystemExit(f"{scenario.path}: no road ground truth (needs OPV2V _bev.png)")
        value, known = raster_lookup(sample.road, grid.cell_centers(), sample.road_valid)
        m = (n > 0) & known
        rng_ = np.hypot(*grid.cell_centers()[m].T)
        rule_rows.append(np.c_[z[m] / n[m], i[m] / n[m], rng_, value[m]])
    rows = np.concatenate(rule_rows)
    low = rows[:, 0] < ROAD_HEIGHT_SPLIT
    right_rule = float((rows[~low, 3] == 0).sum())
    bands = []
    for lo, hi in BANDS:
        b = low & (rows[:, 2] >= lo) & (rows[:, 2] < hi)
        if not b.any():
            continue
        x, y = rows[b, 1], rows[b, 3] > 0.5
        best = max(int(((x < t) == y).sum()) for t in np.quantile(x, np.linspace(0.01, 0.99, 99)))
        right_rule += best
        bands.append(
            {
                "range_m": [lo, hi],
                "cells": int(b.sum()),
                "road_fraction": round(float(y.mean()), 3),
                "best_threshold_accuracy": round(100 * best / b.sum(), 1),
            }
        )
    result = {
        "frames": len(frames),
        "model_accuracy": {
            kind: {
                name: {"cells": c[0], "accuracy": round(100 * c[1] / max(c[0], 1), 1)}
                for name, c in per.items()
            }
            for kind, per in model_counts.items()
        },
        "rule": {
            "cells": len(rows),
            "at_road_height": int(low.sum()),
            "non_road_at_road_height": int((low & (rows[:, 3] == 0)).sum()),
            "height_only_accuracy": round(
                100 * float(((rows[:, 0] < ROAD_HEIGHT_SPLIT) == (rows[:, 3] > 0.5)).mean()), 1
            ),
            "height_and_intensity_accuracy": round(100 * right_rule / len(rows), 1),
            "bands": bands,
        },
    }
    text = json.dumps(result, indent=1)
    print(text)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
