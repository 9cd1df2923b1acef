"""The paper's ablation (GevBEV, EviBEV, BEV, GevBEV-) at equal CPU budget, on validate.

Usage: python tools/equal_budget_ablation.py --init campaign/finetune_mix.pt
           --cpu-minutes 30 --out data/ckpt/ablation
           --val data/carla64/validate data/material64/validate --every 8
           --json docs/results/ablation_equal_budget.json [--plot PNG]

Every variant starts from the same checkpoint (`--init`: its backbone, detector and RoI
head) with new, untrained map heads of its own (`gevbev train --fresh-heads`; GevBEV- also
drops the free-space points), and the whole model is trained on the same stream of fresh
towns (same seed, same order) for the same CPU time. Equal CPU time, not equal steps: a
probe of `--probe-steps` steps per variant measures its CPU seconds per step (the trainer's
CPU time and the stream worker's generation time, as the checkpoint counts them; the first
`--probe-skip` steps, which start the stream, are left out), and each run's schedule gets
the steps that fill `--cpu-minutes`; the run itself stops when its CPU time reaches
`--cpu-minutes` (`gevbev train --stop-after-cpu-hours`), so every variant gets the same CPU
within one step. A variant whose steps get dearer as it trains (the Gaussian heads' spreads
widen) stops before the end of its schedule; the JSON has its planned and trained steps.
CPU time grows with contention (torch's threads spin while they wait for a core): give the
runs the machine to themselves. Then
`gevbev eval` on every validate set (every `--every`-th frame). Resumable: a finished probe,
run or evaluation on disk is reused.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch

REPO = Path(__file__).resolve().parent.parent
VARIANTS = ("gevbev", "evibev", "bev", "gevbev-nofs")
KEYS = (("all", "iou_all"), ("obs", "iou_obs"), ("cal", "calibration_offset"))
#: The paper's Table ablation (OPV2V IoU %, all / obs) and Table uncq (calibration offset).
PAPER = {
    "bev": {"road_all": 72.5, "object_all": 74.1, "road_obs": 76.1, "object_obs": 75.8,
            "road_cal": 0.095, "object_cal": 0.072},
    "evibev": {"road_all": 75.0, "object_all": 75.3, "road_obs": 78.3, "object_obs": 76.3,
               "road_cal": 0.031, "object_cal": 0.010},
    "gevbev-nofs": {"road_all": 59.7, "object_all": 73.1, "road_obs": 62.5, "object_obs": 73.2,
                    "road_cal": None, "object_cal": None},
    "gevbev": {"road_all": 79.5, "object_all": 74.7, "road_obs": 83.1, "object_obs": 76.1,
               "road_cal": 0.044, "object_cal": 0.066},
}  # fmt: skip


def _gevbev(*args: str) -> None:
    cmd = [str(Path(sys.executable).parent / "gevbev"), *args]
    print("$", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def _state(path: Path) -> dict[str, Any]:
    return torch.load(path, map_location="cpu", weights_only=False)  # type: ignore[no-any-return]


def _train_args(args: argparse.Namespace, variant: str) -> list[str]:
    return [
        "train",
        "--stage",
        "one",
        "--init",
        str(args.init),
        "--fresh-heads",
        "--variant",
        variant,
        "--stream",
        args.stream,
        "--seed",
        str(args.seed),
        "--lr",
        str(args.lr),
        "--annealing",
        str(args.annealing),
        "--threads",
        str(args.threads),
        "--workers",
        "1",
    ]


def _cpu_per_step(args: argparse.Namespace, variant: str) -> float:
    """CPU seconds per step of `variant`, from a probe run's history."""
    probe = args.out / f"probe_{variant}.pt"
    if not probe.exists():
        _gevbev(
            *_train_args(args, variant),
            "--steps",
            "100000",
            "--log-every",
            "1",
            "--stop-after-steps",
            str(args.probe_steps),
            "--out",
            str(probe),
        )
    history = _state(probe)["history"]
    first, last = history[args.probe_skip - 1], history[-1]
    return 3600 * (last["cpu_hours"] - first["cpu_hours"]) / (last["step"] - first["step"])


def _metrics(result: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for part, r in (("fused", result), ("ego_only", result["ego_only"])):
        out[part] = {
            f"{layer}_{key}": r[layer][name] for layer in ("road", "object") for key, name in KEYS
        }
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--init", type=Path, required=True)
    p.add_argument("--cpu-minutes", type=float, required=True, help="CPU budget per variant")
    p.add_argument("--out", type=Path, required=True, help="folder for probes and checkpoints")
    p.add_argument("--val", type=Path, nargs="+", required=True, help="validate split(s)")
    p.add_argument("--every", type=int, default=8)
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--plot", type=Path, default=None)
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--stream", default="carla,material")
    p.add_argument("--seed", type=int, default=7101)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--annealing", type=float, default=0.5)
    # 1: under OMP_WAIT_POLICY=PASSIVE a second thread costs ~40 % more CPU per sample
    # (docs/benchmarks/bench_train.md); the 2026-12-24 runs used 2.
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--probe-steps", type=int, default=40)
    p.add_argument("--probe-skip", type=int, default=20)
    args = p.parse_args(argv)
    variants = args.variants.split(",")
    if unknown := sorted(set(variants) - set(VARIANTS)):
        p.error(f"--variants: unknown {unknown}, use some of {VARIANTS}")
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    costs = {v: _cpu_per_step(args, v) for v in variants}
    runs: dict[str, Any] = {}
    for i, v in enumerate(variants):
        steps = max(1, round(60 * args.cpu_minutes / costs[v]))
        ckpt = args.out / f"{v}.pt"
        print(
            f"[{i + 1}/{len(variants)}] {v}: {costs[v]:.2f} CPU-s/step -> {steps} steps "
            f"({(time.monotonic() - t0) / 60:.1f} min so far)",
            flush=True,
        )
        _gevbev(
            *_train_args(args, v),
            "--steps",
            str(steps),
            "--stop-after-cpu-hours",
            str(args.cpu_minutes / 60),
            "--log-every",
            "20",
            "--out",
            str(ckpt),
        )
        state = _state(ckpt)
        runs[v] = {
            "steps_planned": steps,
            "steps": int(state["step"]),
            "samples": int(state["samples_seen"]),
            "towns_seen": state["towns_seen"],
            "cpu_minutes": round(state["cpu_seconds"] / 60, 2),
            "probe_cpu_s_per_step": round(costs[v], 3),
            "val": {},
        }
    for v in variants:
        for split in args.val:
            name = split.parent.name
            out = args.out / f"eval_{v}_{name}.json"
            if not out.exists():
                _gevbev(
                    "eval",
                    "--data",
                    str(split),
                    "--ckpt",
                    str(args.out / f"{v}.pt"),
                    "--every",
                    str(args.every),
                    "--threads",
                    str(args.threads),
                    "--json",
                    str(out),
                )
            result = json.loads(out.read_text())
            runs[v]["val"][name] = {"frames": result["frames"], **_metrics(result)}
    record = {
        "command": "python tools/equal_budget_ablation.py " + " ".join(argv or sys.argv[1:]),
        "init": str(args.init),
        "cpu_minutes_budget": args.cpu_minutes,
        "train": {
            "stream": args.stream,
            "seed": args.seed,
            "lr": args.lr,
            "annealing": args.annealing,
            "threads": args.threads,
        },
        "runs": runs,
        "paper": PAPER,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(record, indent=1) + "\n")
    _print_table(record)
    if args.plot is not None:
        _plot(record, args.plot)
    return 0


def _print_table(record: dict[str, Any]) -> None:
    for v, r in record["runs"].items():
        for name, m in r["val"].items():
            f = m["fused"]
            print(
                f"{v:12} {name:12} steps {r['steps']:4} cpu {r['cpu_minutes']:5.1f} min  road "
                f"{f['road_all']:.1f}/{f['road_obs']:.1f} cal {f['road_cal']:.3f}  object "
                f"{f['object_all']:.1f}/{f['object_obs']:.1f} cal {f['object_cal']:.3f}"
            )


def _plot(record: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = record["runs"]
    names = list(runs)
    splits = list(next(iter(runs.values()))["val"])
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.6))
    panels = (
        ("road_all", "fused road IoU_all (%)"),
        ("object_all", "fused object IoU_all (%)"),
        ("road_cal", "road calibration offset"),
        ("object_cal", "object calibration offset"),
    )
    width = 0.8 / (len(splits) + 1)
    for ax, (key, title) in zip(axes, panels, strict=True):
        for j, split in enumerate(splits):
            vals = [runs[v]["val"][split]["fused"][key] for v in names]
            ax.bar([i + j * width for i in range(len(names))], vals, width, label=split)
        paper = [PAPER[v][key] for v in names]
        ax.bar(
            [i + len(splits) * width for i in range(len(names))],
            [x if x is not None else 0 for x in paper],
            width,
            label="paper (OPV2V)",
            color="0.7",
        )
        ax.set_xticks([i + width * len(splits) / 2 for i in range(len(names))], names)
        ax.set_title(title, fontsize=9)
    axes[0].legend(fontsize=7)
    used = [r["cpu_minutes"] for r in runs.values()]
    fig.suptitle(
        f"Ablation on validate: fresh map heads on {Path(record['init']).name}, "
        f"{record['cpu_minutes_budget']:g} CPU-min planned each ({min(used):.0f}-{max(used):.0f} "
        "used)"
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    sys.exit(main())
