"""The training data path, stage by stage, against v1's (commit addc89b) in the same run.

Run: python -m benchmarks.bench_data [--rounds 3] [--frames 4] [--seed 0] [--no-write]

Each round runs one child process per code version and sensor, in turn: v1 (a temporary git
worktree of addc89b; the material sensor, its only one), then this tree with the material and
the CARLA sensor. A child builds a 64-beam, 3-CAV town (town + traffic), renders its frames
and turns every CAV of every frame into an augmented training sample (build_sample with free
space, geometric augmentation, road and object targets), timing each stage; numpy runs one
thread, as in a StreamSource worker. Rounds alternate the versions, so the shared machine's
load falls on all alike. Prints the per-stage medians and the v1 / new ratios, and writes
docs/benchmarks/bench_data.md and .json. `stage_costs` gives the per-sample figures to other
benchmarks (bench_train's whole-step breakdown).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.child import run_json_child
from benchmarks.record import DOCS, write_record

ROOT = Path(__file__).resolve().parents[1]
V1 = "addc89b"
STAGES = ("town", "render", "build_sample", "augment", "road_targets", "object_targets")

# The child: only APIs both code versions have (v1 has neither frame_sample nor lidar=).
CHILD = r"""
import inspect, json, sys, time
import numpy as np
from gevbev_core.data.augment import GeometricConfig, augment_geometric
from gevbev_core.data.sample import Sample, build_sample, count_points_in_boxes
from gevbev_core.data.synth.generate import make_scenario, render_frame
from gevbev_core.data.types import ScenarioFrame
from gevbev_core.model.gevbev import ModelConfig
import importlib, importlib.util
# v1's layout had no model/heads/: the targets module by the layout present, not by catching
# an ImportError (which would hide a real one)
_heads = importlib.util.find_spec("gevbev_core.model.heads") is not None
_targets = importlib.import_module("gevbev_core.model." + ("heads." if _heads else "") + "targets")
object_targets, road_targets = _targets.object_targets, _targets.road_targets
from gevbev_core.train.data import as_ego

a = json.loads(sys.argv[1])
kw = {"lidar": a["lidar"]} if "lidar" in inspect.signature(make_scenario).parameters else {}
fast = "gt_from_all_cavs" in inspect.signature(build_sample).parameters
fs = ModelConfig().free_space
out = {k: [] for k in a["stages"]}
points = []


def lap(key, t):
    now = time.perf_counter()
    out[key].append(now - t)
    return now


t = time.perf_counter()
sc = make_scenario(a["seed"], frames=a["frames"], cavs=3, beams=64, **kw)
t = lap("town", t)
for k in range(a["frames"]):
    cavs = render_frame(sc, k)
    t = lap("render", t)
    frame = ScenarioFrame(sc.name, cavs[0].frame_index, cavs[0].stamp_ns, cavs)
    for j, cav in enumerate(cavs):
        rng = np.random.default_rng([k, j])
        t = time.perf_counter()
        ego = as_ego(frame, cav.cav_id)
        if fast:  # frame_sample: the ego's points only, GT from every CAV
            s = build_sample(ego, cavs=1, free_space=fs, gt_from_all_cavs=True)
        else:  # v1's load_item: every CAV's sample, then the ego's points
            full = build_sample(ego, free_space=fs)
            own = full.cav_index == 0
            s = Sample(
                scenario=full.scenario, frame_index=full.frame_index, stamp_ns=full.stamp_ns,
                frame_id=full.frame_id, cav_ids=full.cav_ids[:1],
                t_ego_from_cav=full.t_ego_from_cav[:1], points=full.points[own],
                intensity=full.intensity[own], cav_index=full.cav_index[own], boxes=full.boxes,
                box_num_points=count_points_in_boxes(
                    full.points[own & (full.intensity >= 0)], full.boxes.data),
                road=full.road, vehicles=full.vehicles, crop=full.crop,
            )
        t = lap("build_sample", t)
        s, _ = augment_geometric(s, rng, GeometricConfig())
        t = lap("augment", t)
        road_targets(s, rng)
        t = lap("road_targets", t)
        object_targets(s, rng)
        lap("object_targets", t)
        points.append(len(s))
print(json.dumps({"times": out, "points": points}))
"""


def run_child(code: Path, *, lidar: str, seed: int, frames: int) -> dict[str, Any]:
    """One child run of the data path of the tree `code`: per-stage seconds per call."""
    arg = {"lidar": lidar, "seed": seed, "frames": frames, "stages": STAGES}
    one_thread = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    return run_json_child("bench_data", code, CHILD, arg, one_thread)


def stage_costs(runs: list[dict[str, Any]], frames: int) -> dict[str, float]:
    """Per-sample seconds of each stage (medians over the runs' calls; the town shared by its
    frames x 3 samples, a render by its 3), and their sum `sample`."""
    med = {k: float(np.median([x for r in runs for x in r["times"][k]])) for k in STAGES}
    per = {**med, "town": med["town"] / (3 * frames), "render": med["render"] / 3}
    per["sample"] = sum(per[k] for k in STAGES)
    return per


def stream_rate(samples: int, *, workers: int = 1, seed: int = 0) -> dict[str, float]:
    """StreamSource (default configuration) with an idle trainer: samples per second, and per
    sample the workers' generation seconds and the trainer's wait (queue and unpickling
    included), after the first sample (the workers' start)."""
    import itertools
    import time

    from gevbev_core.model.gevbev import ModelConfig
    from gevbev_core.train.stream import StreamConfig, StreamSource

    with StreamSource(ModelConfig(), StreamConfig(seed=seed, workers=workers)) as source:
        it = iter(source)
        next(it)
        wait0, gen0, t = source.wait_s, source.generate_s, time.perf_counter()
        for _ in itertools.islice(it, samples):
            pass
        wall = time.perf_counter() - t
        return {
            "samples_per_s": samples / wall,
            "generate_s": (source.generate_s - gen0) / samples,
            "wait_s": (source.wait_s - wait0) / samples,
        }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--frames", type=int, default=4, help="frames of each child's town")
    p.add_argument("--seed", type=int, default=0, help="town seed of round 0 (+1 per round)")
    p.add_argument("--stream", type=int, default=48, help="StreamSource samples timed (0: skip)")
    p.add_argument("--no-write", action="store_true", help="print only, leave docs/ alone")
    args = p.parse_args()
    versions = {"v1 material": None, "new material": "material", "new carla": "carla"}
    runs: dict[str, list[dict[str, Any]]] = {k: [] for k in versions}
    with tempfile.TemporaryDirectory(prefix="gevbev-v1-") as tmp:
        v1 = Path(tmp) / "v1"
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(v1), V1], check=True
        )
        try:
            for r in range(args.rounds):
                for name, lidar in versions.items():
                    code = v1 if lidar is None else ROOT
                    res = run_child(
                        code, lidar=lidar or "material", seed=args.seed + r, frames=args.frames
                    )
                    runs[name].append(res)
                    ms = stage_costs([res], args.frames)["sample"] * 1e3
                    print(f"round {r + 1}/{args.rounds} {name}: {ms:.0f} ms/sample", flush=True)
        finally:
            subprocess.run(
                ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(v1)], check=False
            )
    cost = {k: stage_costs(v, args.frames) for k, v in runs.items()}
    pts = {k: int(np.median([x for r in v for x in r["points"]])) for k, v in runs.items()}
    rows = []
    for stage in (*STAGES, "sample"):
        row: dict[str, object] = {"stage (ms per sample)": stage}
        row.update({k: f"{cost[k][stage] * 1e3:.1f}" for k in versions})
        row["v1 / new (material)"] = (
            f"{cost['v1 material'][stage] / cost['new material'][stage]:.2f}"
        )
        rows.append(row)
    rows.append(
        {"stage (ms per sample)": "points per sample (median)", **pts, "v1 / new (material)": ""}
    )
    for row in rows:
        print(" | ".join(str(v) for v in row.values()))
    stream = stream_rate(args.stream, seed=args.seed) if args.stream else {}
    if stream:
        print(
            f"StreamSource, 1 worker, idle trainer, {args.stream} samples: "
            f"{stream['samples_per_s']:.2f} samples/s (generation {stream['generate_s']:.3f} "
            f"s/sample, trainer wait {stream['wait_s']:.3f} s/sample)"
        )
    if not args.no_write:
        notes = (
            f"{args.rounds} rounds x (v1 material, new material, new carla), interleaved; each "
            f"child a new 64-beam 3-CAV town of {args.frames} frames (seed {args.seed} + round), "
            "numpy single-threaded. Per sample: the town's cost / (3 x frames), a render's / 3, "
            "the rest per call (medians). The machine is shared with other engineers' work: "
            "compare the columns, not the absolute figures with other records."
        )
        if stream:
            notes += (
                f"\n\nStreamSource (default configuration: CARLA 64-beam towns of 8 frames, "
                f"pool 4), 1 worker, an idle trainer, {args.stream} samples after the first: "
                f"{stream['samples_per_s']:.2f} samples/s; the worker generates a sample in "
                f"{stream['generate_s']:.3f} s, the trainer waits {stream['wait_s']:.3f} s per "
                "sample (queue and unpickling included)."
            )
        write_record(
            "bench_data", "Training data path per sample: v1 (addc89b) vs new", rows, notes
        )
        (DOCS / "bench_data.json").write_text(
            json.dumps(
                {
                    "frames": args.frames,
                    "rounds": args.rounds,
                    "cost_s": cost,
                    "points": pts,
                    "stream": stream,
                },
                indent=1,
            )
            + "\n"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
