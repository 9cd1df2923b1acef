"""The training campaign's learning curve: validate-split figures of checkpoints at milestones.

Usage:
  python tools/learning_curve.py add --ckpt CKPT --label NAME --data DIR [DIR ...]
      [--every 8] [--threads 1] [--json docs/results/learning_curve.json]
  python tools/learning_curve.py plot [--json ...] [--png docs/images/learning_curve.png]

`add` evaluates CKPT with `gevbev eval` on every DIR (validate splits only: the test split is
for final tables; a DIR whose scenarios do not say split=validate is refused) and appends one
point: the checkpoint's record (steps, stage one's samples seen in all: in this run and every
run it was built on, where a stage-two or heads run adds none; distinct towns, CPU-hours of
its own run) and per data set fused road / object IoU_all, AP@0.5 (global, and stage one
alone) and the calibration offsets. A point of the same label is replaced. `plot` draws every
metric against the samples seen, one line per data set.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
METRICS = (
    ("road_iou_all", "fused road IoU_all"),
    ("object_iou_all", "fused object IoU_all"),
    ("ap50", "AP@0.5 (global; dashed: stage one)"),
    ("road_calibration", "road calibration offset (lower is better)"),
)


def _split_of(data: Path) -> str | None:
    """The split a data folder belongs to, from its path (OPV2V layout: .../<split>/...)."""
    parts = data.resolve().parts
    return next((p for p in reversed(parts) if p in ("train", "validate", "test")), None)


def _record(ckpt: Path) -> dict[str, Any]:
    from gevbev_core.model.checkpoint import checkpoint_summary, read_checkpoint

    summary = checkpoint_summary(read_checkpoint(ckpt))
    init = summary.get("init") or {}
    total, link = 0, summary
    while link:  # stage one's samples, of this run and of every run it was built on
        if link.get("stage") not in ("two", "heads"):
            total += link.get("samples_seen") or 0
        link = link.get("init") or {}
    return {
        "checkpoint": str(ckpt),
        "step": summary.get("step"),
        "samples_seen_total": total,
        "towns_seen": summary.get("towns_seen"),
        "cpu_hours_own": summary.get("cpu_hours"),
        "data": summary.get("data"),
        "init": init or None,
    }


def _evaluate(ckpt: Path, data: Path, every: int, threads: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "eval.json"
        cmd = [
            sys.executable, "-m", "gevbev_ros.cli", "eval", "--data", str(data), "--ckpt",
            str(ckpt), "--every", str(every), "--threads", str(threads), "--json", str(out),
        ]  # fmt: skip
        subprocess.run(cmd, check=True, cwd=REPO)
        res = json.loads(out.read_text())
    det = res["detection"]
    return {
        "frames": res["frames"],
        "road_iou_all": res["road"]["iou_all"],
        "object_iou_all": res["object"]["iou_all"],
        "ap50": det["ap50"],
        "ap50_stage_one": det.get("stage_one", {}).get("ap50"),
        "road_calibration": res["road"]["calibration_offset"],
        "object_calibration": res["object"]["calibration_offset"],
    }


def add(args: argparse.Namespace) -> int:
    for data in args.data:
        if _split_of(data) != "validate":
            print(f"learning_curve: {data} is not a validate split", file=sys.stderr)
            return 2
    point: dict[str, Any] = {"label": args.label, **_record(args.ckpt), "every": args.every}
    point["sets"] = {}
    for data in args.data:
        t = time.monotonic()
        point["sets"][data.parent.name] = _evaluate(args.ckpt, data, args.every, args.threads)
        print(f"learning_curve: {data} done in {time.monotonic() - t:.0f} s", flush=True)
    point["evaluated"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    curve = json.loads(args.json.read_text()) if args.json.is_file() else {"points": []}
    curve["points"] = [p for p in curve["points"] if p["label"] != args.label] + [point]
    curve["points"].sort(key=lambda p: p["samples_seen_total"])
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(curve, indent=1) + "\n")
    print(json.dumps(point["sets"], indent=1))
    return 0


def plot(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = json.loads(args.json.read_text())["points"]
    sets = sorted({name for p in points for name in p["sets"]})
    fig, axes = plt.subplots(1, len(METRICS), figsize=(4.2 * len(METRICS), 3.6))
    for ax, (key, title) in zip(axes, METRICS, strict=True):
        for k, name in enumerate(sets):
            have = [p for p in points if name in p["sets"]]
            x = [p["samples_seen_total"] for p in have]
            color = f"C{k}"
            ax.plot(x, [p["sets"][name][key] for p in have], "o-", color=color, label=name)
            if key == "ap50":
                y1 = [p["sets"][name]["ap50_stage_one"] for p in have]
                ax.plot(x, y1, "s--", color=color, alpha=0.6)
        for p in points:
            ax.annotate(p["label"], (p["samples_seen_total"], ax.get_ylim()[0]), fontsize=6,
                        rotation=90, va="bottom", ha="right", alpha=0.6)  # fmt: skip
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("samples seen by stage one (all runs)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("learning curve on the validate splits (docs/results/learning_curve.json)")
    fig.tight_layout()
    args.png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.png, dpi=110)
    print(f"learning_curve: wrote {args.png}")
    return 0


def main(argv: list[str] | None = None) -> int:
    sys.path.insert(0, str(REPO))
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="action", required=True)
    a = sub.add_parser("add", help="evaluate a checkpoint and append its point")
    a.add_argument("--ckpt", type=Path, required=True)
    a.add_argument("--label", required=True)
    a.add_argument("--data", type=Path, nargs="+", required=True, help="validate split folders")
    a.add_argument("--every", type=int, default=8, help="every k-th frame of each scenario")
    # 1, as `gevbev eval`: under its OMP_WAIT_POLICY=PASSIVE 2 were slower (platform-notes)
    a.add_argument("--threads", type=int, default=1)
    p = sub.add_parser("plot", help="draw the curve")
    p.add_argument("--png", type=Path, default=REPO / "docs/images/learning_curve.png")
    for q in (a, p):
        q.add_argument("--json", type=Path, default=REPO / "docs/results/learning_curve.json")
    args = parser.parse_args(argv)
    return add(args) if args.action == "add" else plot(args)


if __name__ == "__main__":
    sys.exit(main())
