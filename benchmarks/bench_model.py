"""Per-frame latency of one CAV's full GevBEV forward pass on a 64-beam cloud, by stage.

Stages: prepare (finite filter, free space, crop), voxelize, encoder, decoder, height
compression, road head, object head, detection head + decode, fields (numpy) and the
evidence map at 0.4 m over +-50 m (EvidenceField.rasterize of both layers). Median and p90 of
interleaved repeated runs after warm-up; torch threads as given (default 2); the process keeps
freed memory as cav_node does (gevbev_core/memory.py) unless --default-malloc.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.child import ROOT, worktrees

V1 = "addc89b"


def _cloud(beams: int, seed: int) -> Any:
    import inspect

    from gevbev_core.data.synth.generate import make_scenario, render_frame

    # The same cloud for every code version: the material sensor's (102k points at 64 beams),
    # which v1's make_scenario (no lidar argument) always makes; CARLA's sensor gives ~56k.
    sensor: dict[str, Any] = {}
    if "lidar" in inspect.signature(make_scenario).parameters:
        sensor["lidar"] = "material"
    scenario = make_scenario(seed, frames=1, cavs=2, beams=beams, **sensor)
    return render_frame(scenario, 0)[0].points


def run(
    ckpt: Path | None,
    *,
    beams: int,
    runs: int,
    threads: int,
    seed: int,
    head_precision: str,
    network: str | None = None,
    keep_memory: bool = True,
) -> dict[str, Any]:
    from gevbev_core.data.types import GridSpec
    from gevbev_core.evidential.field import (
        EvidenceField,
        draw_observed_shared,
        rasterize_shared,
    )
    from gevbev_core.model.checkpoint import load_checkpoint
    from gevbev_core.model.gevbev import GevBEV, ModelConfig
    from gevbev_core.model.runtime import Perception
    from gevbev_core.model.sparse.voxelize import PointBatch

    torch.set_num_threads(threads)
    if keep_memory:  # as cav_node
        from gevbev_core.memory import keep_freed_memory

        keep_freed_memory()
    if ckpt is None:
        shipped = Path(__file__).resolve().parent.parent / "gevbev_core" / "weights" / "gevbev.pt"
        ckpt = shipped if shipped.is_file() else None
    if network is not None:  # an untrained network: its latency only
        from gevbev_core.model.networks import network_config

        torch.manual_seed(0)
        model = GevBEV(network_config(network)).eval()
    else:
        model = load_checkpoint(ckpt)[0] if ckpt else GevBEV(ModelConfig()).eval()
    model.set_head_precision(head_precision)
    perception = Perception(model)
    cloud = _cloud(beams, seed)
    grid = GridSpec.centered(50.0, 0.4)
    times: dict[str, list[float]] = {}

    def lap(name: str, t0: float) -> float:
        t1 = time.perf_counter()
        times.setdefault(name, []).append(1000 * (t1 - t0))
        return t1

    n_points = 0
    for run_index in range(runs + 3):
        with torch.no_grad():
            t = time.perf_counter()
            t_start = t
            xyz, inten, _ = perception.prepare(cloud)
            n_points = len(xyz)
            points = PointBatch(
                torch.from_numpy(xyz),
                torch.from_numpy(inten),
                torch.zeros(len(xyz), dtype=torch.int64),
                1,
            )
            t = lap("prepare", t)
            bb = model.backbone
            vox = bb.voxelize(points)
            t = lap("voxelize", t)
            del vox
            feats = bb(points)
            t = lap("backbone (all)", t)
            road, obj = model.map_heads(feats.p2)
            t = lap("road + object heads", t)
            det = model.det_head(feats.p4)
            dets = model.det_head.decode(det)
            t = lap("detection head + decode", t)
            if model.roi_head is not None:
                model.keypoints(feats, points, dets, [cloud.frame_id])
                t = lap("stage-two keypoints", t)
            fields_r = model.road_head.to_fields(road, [cloud.frame_id])
            fields_o = model.object_head.to_fields(obj, [cloud.frame_id])
            t = lap("fields", t)
            fr, fo = fields_r[0], fields_o[0]
            if isinstance(fr, EvidenceField) and isinstance(fo, EvidenceField):
                rasterize_shared([fr, fo], grid)
            else:  # the bev variant's softmax fields
                fr.rasterize(grid)
                fo.rasterize(grid)
            t = lap("evidence map 0.4 m", t)
            # the standalone voxelize pass only splits the stages; the backbone repeats it
            times.setdefault("total", []).append(1000 * (t - t_start) - times["voxelize"][-1])
            if isinstance(fr, EvidenceField) and isinstance(fo, EvidenceField):
                # The general pair path on the same cells, for comparison (not in the total).
                t = time.perf_counter()
                draw_observed_shared([fr, fo], grid.cell_centers())
                lap("evidence map, pair path (reference)", t)
            del dets
        if run_index < 3:  # warm-up
            for v in times.values():
                v.pop()
    stages = {
        name: {
            "median_ms": round(statistics.median(v), 1),
            "p90_ms": round(float(np.percentile(v, 90)), 1),
        }
        for name, v in times.items()
    }
    return {
        "beams": beams,
        "points_in": len(cloud),
        "points_model": n_points,
        "threads": threads,
        "head_precision": head_precision,
        "malloc": "keeps freed memory" if keep_memory else "glibc default",
        "runs": runs,
        "variant": model.config.variant,
        "network": network or "checkpoint",
        "stages": stages,
        "target_total_ms": 100,
    }


def against_v1(
    rounds: int, child_args: list[str], *, runs: int, threads: int, seed: int
) -> dict[str, Any]:
    """v1 (commit addc89b: its code and shipped weights, in a temporary git worktree) and this
    tree (child_args) as child processes, interleaved for `rounds` rounds: per round each one's
    median total, and the ratio new / v1 of the medians over rounds."""
    import subprocess
    import sys
    import tempfile

    common = ["--no-write", "--runs", str(runs), "--threads", str(threads), "--seed", str(seed)]
    totals: dict[str, list[float]] = {"v1": [], "new": []}
    points: dict[str, int] = {}
    with (
        tempfile.TemporaryDirectory(prefix="gevbev-bench-model-") as tmp,
        worktrees(Path(tmp), {"v1": V1}) as trees,
    ):
        v1 = trees["v1"]
        for r in range(rounds):
            for name, code, extra in (("v1", v1, []), ("new", ROOT, child_args)):
                out = Path(tmp) / f"{name}{r}.json"
                cmd = [sys.executable, "-m", "benchmarks.bench_model", *common, *extra]
                done = subprocess.run(
                    [*cmd, "--json", str(out)],
                    cwd=code,
                    env={**os.environ, "PYTHONPATH": str(code)},
                    capture_output=True,
                    text=True,
                    check=False,
                )
                if done.returncode != 0:
                    raise RuntimeError(f"bench_model child {name} failed:\n{done.stderr}")
                res = json.loads(out.read_text())
                totals[name].append(res["stages"]["total"]["median_ms"])
                points[name] = res["points_in"]
                print(f"round {r + 1}/{rounds} {name}: {totals[name][-1]:.1f} ms", flush=True)
    med = {k: statistics.median(v) for k, v in totals.items()}
    return {
        "rounds": rounds,
        "totals_ms": totals,
        "median_ms": med,
        "ratio_new_over_v1": med["new"] / med["v1"],
        "points_in": points,
        "new_args": child_args,
        "target_ratio": 0.43,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="gevbev bench", description=__doc__)
    p.add_argument(
        "--ckpt", type=Path, default=None, help="checkpoint (default: the shipped weights)"
    )
    p.add_argument(
        "--network",
        default=None,
        help="time an untrained network of gevbev_core/model/networks.py instead of --ckpt",
    )
    p.add_argument("--beams", type=int, default=64, choices=(32, 64))
    p.add_argument("--runs", type=int, default=15)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=4242)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--no-write", action="store_true", help="leave docs/benchmarks alone")
    p.add_argument(
        "--v1-rounds",
        type=int,
        default=0,
        help="also time v1 (addc89b's code and weights) against this configuration in child "
        "processes, interleaved, this many rounds; the record gets the ratio",
    )
    p.add_argument(
        "--head-precision",
        default="fp32",
        choices=("fp32", "bf16"),
        help="distribution heads' dense convs (GevBEV.set_head_precision)",
    )
    p.add_argument(
        "--default-malloc",
        action="store_true",
        help="leave glibc's malloc settings as they are (cav_node keeps freed memory: "
        "gevbev_core/memory.py)",
    )
    args = p.parse_args(argv)
    result = run(
        args.ckpt,
        beams=args.beams,
        runs=args.runs,
        threads=args.threads,
        seed=args.seed,
        head_precision=args.head_precision,
        network=args.network,
        keep_memory=not args.default_malloc,
    )
    print(json.dumps(result, indent=1))
    if args.v1_rounds:
        child = ["--head-precision", args.head_precision]
        child += ["--network", args.network] if args.network else []
        child += ["--ckpt", str(args.ckpt.resolve())] if args.ckpt else []
        child += ["--default-malloc"] if args.default_malloc else []
        result["v1"] = against_v1(
            args.v1_rounds, child, runs=args.runs, threads=args.threads, seed=args.seed
        )
        v = result["v1"]
        print(
            f"v1 {v['median_ms']['v1']:.1f} ms, new {v['median_ms']['new']:.1f} ms: new / v1 = "
            f"{v['ratio_new_over_v1']:.2f} (target <= 0.43)"
        )
    if args.json:
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    if not args.no_write:
        from benchmarks.record import write_record

        rows = [{"stage": k, **v} for k, v in result["stages"].items()]
        what = f"untrained network {args.network}" if args.network else "the checkpoint"
        notes = (
            f"{what}; {result['beams']}-beam synthetic cloud, {result['points_in']} points in, "
            f"{result['points_model']} to the model (with free-space points, cropped), "
            f"{result['threads']} torch threads, heads {result['head_precision']}, malloc: "
            f"{result['malloc']}, "
            f"{result['runs']} runs after 3 warm-ups; "
            f"target: total <= 100 ms. 'backbone (all)' includes voxelize (timed alone too; the "
            "total counts it once); the pair path is the general evidence sum on the same cells, "
            "timed for comparison and not in the total."
        )
        if "v1" in result:
            v = result["v1"]
            notes += (
                f"\n\nAgainst v1 (addc89b's code and shipped weights, temporary worktree; its "
                "process with glibc's default malloc, as its nodes ran), "
                f"{v['rounds']} interleaved rounds of child processes (same cloud: "
                f"{v['points_in']} points in), median totals: v1 {v['median_ms']['v1']:.1f} ms, "
                f"new {v['median_ms']['new']:.1f} ms, **new / v1 = "
                f"{v['ratio_new_over_v1']:.2f}** (target <= 0.43); per round: v1 "
                f"{v['totals_ms']['v1']}, new {v['totals_ms']['new']}."
            )
        print(write_record("bench_model", "GevBEV forward latency per CAV frame", rows, notes))
        name = "bench_model.json"
        (Path(__file__).resolve().parent.parent / "docs" / "benchmarks" / name).write_text(
            json.dumps(result, indent=1) + "\n"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
