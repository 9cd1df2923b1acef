"""Training throughput, samples per CPU-hour: v1's training step (commit addc89b) against this
tree's, in the same run, with this tree's step broken down by stage.

Run: python -m benchmarks.bench_train [--rounds 3] [--steps 6] [--baseline COMMIT] [--no-write]

One 64-beam, 3-CAV town of 4 frames (this tree's `gevbev synth`, material sensor: the only one
v1 has) is written once; each round then runs one child process per configuration, in turn
(rounds interleave them, so the shared machine's load falls on all alike). A child trains
`steps` steps of batch 2 on it (after 2 warm-up steps) the way its code's `gevbev train` does:
every sample read, built (free space), augmented and given targets, then forward, losses,
backward and AdamW; it counts the process's CPU seconds (all threads) per sample, data
preparation included (in-process, so that no loader process's CPU escapes the count).
Configurations (CONFIGS): v1 (at --threads, 2 by default, as its `gevbev train` ran, and at
1 thread); this tree with each lever off and on (glibc malloc keeping freed memory, torch
threads, the network); and `profile`, the default configuration timed stage by stage
(its extra voxelize pass and timers make it a little slower; it is not compared). Writes
docs/benchmarks/bench_train.md and .json.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.child import ROOT, run_json_child, worktrees
from benchmarks.record import DOCS, write_record

V1 = "addc89b"
#: name -> child settings; V1_CONFIGS run the v1 worktree, the others this tree.
CONFIGS: dict[str, dict[str, Any]] = {
    "v1": {},
    "v1, 1 thread": {"threads": 1},
    "new fast": {"network": "fast"},
    "new fast + malloc": {"network": "fast", "malloc": True},
    "new fast + malloc, 1 thread": {"network": "fast", "malloc": True, "threads": 1},
    "new lite + malloc, 1 thread": {"network": "lite", "malloc": True, "threads": 1},
}
#: the configurations that run v1's worktree
V1_CONFIGS = ("v1", "v1, 1 thread")
#: what `gevbev train` runs (glibc keeping freed memory, torch threads 1)
DEFAULT = "new fast + malloc, 1 thread"
PROFILE = {**CONFIGS[DEFAULT], "profile": True}
STAGES = (
    "read",
    "sample",
    "augment",
    "targets",
    "voxelize",
    "backbone",
    "map heads",
    "det head",
    "losses",
    "backward",
    "optimizer",
)

# The child: the APIs both code versions have, plus this tree's levers when asked for.
CHILD = r"""
import json, sys, time
a = json.loads(sys.argv[1])
if a.get("malloc"):
    try:
        from gevbev_core.memory import keep_freed_memory
    except ImportError:  # a --baseline tree from before the module moved out of train/
        from gevbev_core.train.memory import keep_freed_memory
    keep_freed_memory()
import numpy as np
import torch
from gevbev_core.model.gevbev import GevBEV, ModelConfig
from gevbev_core.train.data import collate, list_items, load_item

torch.set_num_threads(a["threads"])
torch.manual_seed(0)
if a.get("network"):
    from gevbev_core.model.networks import network_config
    cfg = network_config(a["network"])
else:
    cfg = ModelConfig()
model = GevBEV(cfg).train()
opt = torch.optim.AdamW(model.parameters(), lr=1e-3, betas=(0.95, 0.999), weight_decay=0.01)
items = list_items(a["data"])
profile = a.get("profile", False)
split = {k: 0.0 for k in a["stages"]}
cpu = wall = 0.0
generator = torch.Generator().manual_seed(0)


def lap(key, t):
    now = time.process_time()
    split[key] += now - t
    return now


for step in range(a["warmup"] + a["steps"]):
    if step == a["warmup"]:
        split = {k: 0.0 for k in split}
        cpu0, wall0 = time.process_time(), time.perf_counter()
    t = time.process_time()
    picks = [(2 * step + k) % len(items) for k in range(2)]
    if profile:  # frame_sample's stages one by one (this tree's API)
        from gevbev_core.data.augment import GeometricConfig, augment_geometric
        from gevbev_core.data.sample import build_sample
        from gevbev_core.model.heads.targets import object_targets, road_targets
        from gevbev_core.train.data import TrainSample, _scenario, as_ego
        batch = []
        for i in picks:
            rng = np.random.default_rng([step, i])
            item = items[i]
            frame = _scenario(item.scenario_dir).read_frame(item.frame_index)
            t = lap("read", t)
            s = build_sample(as_ego(frame, item.cav_id), cavs=1, free_space=cfg.free_space,
                             gt_from_all_cavs=True)
            t = lap("sample", t)
            s, _ = augment_geometric(s, rng, GeometricConfig())
            t = lap("augment", t)
            batch.append(TrainSample(s, road_targets(s, rng), object_targets(s, rng)))
            t = lap("targets", t)
    else:
        batch = [load_item(items[i], cfg, np.random.default_rng([step, i]), augment=True)
                 for i in picks]
    points, targets = collate(batch)
    t = time.process_time()
    if profile:
        model.backbone.voxelize(points)
        t0 = time.process_time()
        feats = model.backbone(points)
        t1 = time.process_time()
        split["voxelize"] += t0 - t
        split["backbone"] += (t1 - t0) - (t0 - t)  # its own voxelize counted once
        t = t1
        from gevbev_core.model.gevbev import ModelOutput
        road, obj = model.map_heads(feats.p2)
        t = lap("map heads", t)
        det = model.det_head(feats.p4)
        t = lap("det head", t)
        out = ModelOutput(backbone=feats, road=road, object=obj, det=det)
    else:
        out = model(points)
        t = lap("backbone", t)  # the whole forward
    loss, _ = model.loss(out, targets, epoch=0.5, annealing_epochs=1.0, generator=generator)
    t = lap("losses", t)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    t = lap("backward", t)
    torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
    opt.step()
    lap("optimizer", t)
cpu = time.process_time() - cpu0
wall = time.perf_counter() - wall0
n = 2 * a["steps"]
print(json.dumps({"cpu_per_sample": cpu / n, "wall_per_sample": wall / n,
                  "split": {k: v / n for k, v in split.items()}}))
"""


def run_child(code: Path, data: Path, args: dict[str, Any]) -> dict[str, Any]:
    """One child run of the training step of the tree `code`."""
    arg = {"data": str(data), "stages": STAGES, **args}
    return run_json_child("bench_train", code, CHILD, arg, {"OMP_WAIT_POLICY": "PASSIVE"})


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--steps", type=int, default=6, help="timed steps per child (batch 2)")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument(
        "--threads",
        type=int,
        default=2,
        help="torch threads of a child whose configuration sets none",
    )
    p.add_argument("--seed", type=int, default=5)
    p.add_argument("--no-write", action="store_true", help="print only, leave docs/ alone")
    p.add_argument(
        "--baseline",
        metavar="COMMIT",
        help=f"also run `{DEFAULT}` with the code of COMMIT (a temporary worktree), "
        "interleaved: the paired gain of the changes since COMMIT",
    )
    args = p.parse_args()
    odd = [
        k for k, c in CONFIGS.items() if c.get("threads", args.threads) not in (1, args.threads)
    ]
    if odd:  # "x v1 at its threads" needs a v1 run at each configuration's thread count
        p.error(f"configurations {odd} set threads other than 1 or --threads {args.threads}")
    common = {"steps": args.steps, "warmup": args.warmup, "threads": args.threads}
    configs = dict(CONFIGS)
    base_name = f"{DEFAULT} at {args.baseline}" if args.baseline else None
    if base_name:
        configs[base_name] = CONFIGS[DEFAULT]
    runs: dict[str, list[dict[str, Any]]] = {k: [] for k in [*configs, "profile"]}
    with tempfile.TemporaryDirectory(prefix="gevbev-bench-train-") as tmp:
        from gevbev_core.data.synth import generate

        data = Path(tmp) / "data"
        generate(data, scenarios=1, frames=4, cavs=3, seed=args.seed, beams=64, split="train",
                 points_format="bin", lidar="material", progress=False)  # fmt: skip
        commits = {"v1": V1, **({base_name: args.baseline} if base_name else {})}
        with worktrees(Path(tmp), commits) as trees:
            for r in range(args.rounds):
                for name, extra in [*configs.items(), ("profile", PROFILE)]:
                    code = trees.get("v1" if name in V1_CONFIGS else name, ROOT)
                    res = run_child(code, data / "train", {**common, **extra})
                    runs[name].append(res)
                    print(
                        f"round {r + 1}/{args.rounds} {name}: {res['cpu_per_sample']:.2f} "
                        f"CPU-s/sample ({res['wall_per_sample']:.2f} s wall)",
                        flush=True,
                    )
    cpu = {k: float(np.median([r["cpu_per_sample"] for r in v])) for k, v in runs.items()}

    def v1_at(config: dict[str, Any]) -> str:
        """The v1 configuration with the torch threads of `config`."""
        return "v1, 1 thread" if config.get("threads", args.threads) == 1 else "v1"

    rows: list[dict[str, object]] = [
        {
            "configuration": k,
            "CPU-s per sample (median)": f"{cpu[k]:.2f}",
            "samples per CPU-hour": f"{3600 / cpu[k]:.0f}",
            "x v1": f"{cpu['v1'] / cpu[k]:.2f}",
            "x v1 at its threads": f"{cpu[v1_at(configs[k])] / cpu[k]:.2f}",
        }
        for k in configs
    ]
    split = {s: float(np.median([r["split"][s] for r in runs["profile"]])) for s in STAGES}
    total = sum(split.values())
    for row in rows:
        print(" | ".join(str(v) for v in row.values()))
    print(f"profile of {DEFAULT} (CPU-s per sample, {cpu['profile']:.2f} in all):")
    for s in STAGES:
        print(f"  {s:12} {split[s]:.3f}  {100 * split[s] / total:4.1f} %")
    paired = ""
    if base_name:
        ratios = [
            b["cpu_per_sample"] / n["cpu_per_sample"]
            for b, n in zip(runs[base_name], runs[DEFAULT], strict=True)
        ]
        paired = (
            f"\n\nPaired against {args.baseline} (`{DEFAULT}`, its CPU-s per sample over this "
            f"tree's, per round): {', '.join(f'{x:.3f}' for x in ratios)}; median "
            f"{float(np.median(ratios)):.3f}."
        )
        print(paired.strip())
    if not args.no_write:
        notes = (
            f"{args.rounds} rounds x {len(configs)} configurations, interleaved; each child "
            f"trains {args.steps} steps of batch 2 after {args.warmup} warm-up steps on one "
            "64-beam 3-CAV material-sensor town of 4 frames, torch threads "
            f"{args.threads} unless the configuration says otherwise, OMP_WAIT_POLICY=PASSIVE "
            "(as the `gevbev` CLI sets it), data prepared in-process; CPU seconds of the child "
            "process "
            "(all threads) per sample, medians over rounds. The speed of machines of this kind "
            "drifts within the hour: compare the columns of one run, not figures across "
            f"records.{paired}\n\n"
            f"Step profile of `{DEFAULT}` (CPU-s per sample, medians; the child times each stage "
            "with process_time, forward split by module; 'targets' = road and object target "
            "sampling, 'losses' includes the detection head's target assignment):\n\n"
            "| stage | CPU-s per sample | share |\n|---|---|---|\n"
            + "\n".join(
                f"| {s} | {split[s]:.3f} | {100 * split[s] / total:.1f} % |" for s in STAGES
            )
        )
        write_record("bench_train", "Training throughput: v1 (addc89b) vs new", rows, notes)
        (DOCS / "bench_train.json").write_text(
            json.dumps(
                {"configs": configs, "runs": runs, "cpu_per_sample": cpu, "profile": split},
                indent=1,
            )
            + "\n"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
