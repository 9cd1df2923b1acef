"""The model commands of the gevbev CLI: train (stage one, two or heads), eval, cpm-sweep."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["COMMANDS", "add_cpm_sweep", "add_eval", "add_train"]


def _cmd_train(args: argparse.Namespace) -> int:
    """One stage of training (under torchrun: this process's rank of it); a GevbevError (bad
    data, config, checkpoint) is printed as `gevbev train: ...` and gives exit code 1."""
    import math

    import torch.distributed as dist

    from gevbev_core.errors import GevbevError
    from gevbev_core.memory import keep_freed_memory
    from gevbev_core.train.loop import TrainConfig, init_distributed, run

    keep_freed_memory()  # gevbev_core/memory.py: fewer page faults per step
    if args.stage != "one" and args.init is None:
        print(f"gevbev train: --stage {args.stage} needs --init CKPT", file=sys.stderr)
        return 2
    if (args.data is None) == (args.stream is None):
        print("gevbev train: give one of --data DIR and --stream SENSORS", file=sys.stderr)
        return 2
    if args.fresh_heads and (args.stage != "one" or args.init is None):
        print("gevbev train: --fresh-heads is for --stage one with --init CKPT", file=sys.stderr)
        return 2
    if args.stream_beams is not None and args.stream is None:
        print("gevbev train: --stream-beams needs --stream", file=sys.stderr)
        return 2
    if args.stream is not None and args.stage == "two":
        print(
            "gevbev train: --stage two trains on --data (its cache), not --stream", file=sys.stderr
        )
        return 2
    given = {
        k: v
        for k, v in {
            "steps": args.steps,
            "batch_size": args.batch_size,
            "micro_batch": args.micro_batch,
            "lr": args.lr,
            "annealing": args.annealing,
            "seed": args.seed,
            "threads": args.threads,
            "device": args.device,
            "checkpoint_minutes": args.checkpoint_minutes,
            "stop_after_minutes": args.stop_after_minutes,
            "stop_after_steps": args.stop_after_steps,
            "stop_after_cpu_hours": args.stop_after_cpu_hours,
            "log_every": args.log_every,
        }.items()
        if v is not None
    }
    try:
        ranks = init_distributed(args.device)
        stage, source, defaults = _stage(args, ranks)
        if "steps" not in given and args.data is not None and args.stage != "two":
            batch = given.get("batch_size", defaults.get("batch_size", 2))
            defaults["steps"] = math.ceil(args.epochs * len(source) / batch)
        config = TrainConfig(**{**defaults, **given})
        log = print if ranks.rank == 0 else (lambda _: None)
        run(stage, source, args.out, config, ranks=ranks, log=log)
    except GevbevError as exc:
        print(f"gevbev train: {exc}", file=sys.stderr)
        return 1
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    return 0


def _stage(args: argparse.Namespace, ranks: Any) -> tuple[Any, Any, dict[str, Any]]:
    """The stage, this rank's sample source and the stage's default TrainConfig fields."""
    import torch

    from gevbev_core.errors import ConfigError
    from gevbev_core.model.gevbev import GevBEV
    from gevbev_core.model.networks import network_config
    from gevbev_core.train.source import FolderSource, ListSource
    from gevbev_core.train.stream import StreamConfig, StreamSource

    seed = args.seed or 0
    shard = {"rank": ranks.rank, "world_size": ranks.world_size}
    if args.stage == "two":
        from gevbev_core.train.stage_two import STAGE_TWO_DEFAULTS, StageTwo

        two = StageTwo(
            args.data,
            args.init,
            every=args.every,
            log=print if ranks.rank == 0 else (lambda _: None),
        )
        return two, ListSource(two.samples, seed=seed, **shard), dict(STAGE_TWO_DEFAULTS)
    if args.stage == "heads":
        from gevbev_core.train.heads import HEADS_DEFAULTS, HeadsStage

        stage: Any = HeadsStage(args.init, args.variant, seed)
        defaults = dict(HEADS_DEFAULTS)
    else:
        from gevbev_core.train.stage_one import StageOne

        torch.manual_seed(seed)  # the initial weights
        if args.fresh_heads:
            stage, defaults = StageOne.with_fresh_heads(args.init, args.variant, seed), {}
        elif args.init is not None:  # fine-tuning: the checkpoint's network and variant
            stage, defaults = StageOne.continue_from(args.init), {}
            if stage.model.config.variant != args.variant:
                raise ConfigError(
                    f"--init {args.init} is a {stage.model.config.variant} model, not "
                    f"--variant {args.variant}: leave --variant out or give its own"
                )
        else:
            stage, defaults = StageOne(GevBEV(network_config(args.network, args.variant))), {}
    config = stage.model.config
    if args.stream is not None:
        lidar = tuple(args.stream.split(","))
        beams = tuple(int(b) for b in args.stream_beams.split(",")) if args.stream_beams else None
        stream = StreamConfig(
            seed=seed, lidar=lidar, beams=beams or StreamConfig.beams, workers=args.workers
        )
        return stage, StreamSource(config, stream, **shard), defaults
    return (
        stage,
        FolderSource(args.data, config, seed=seed, workers=args.workers, **shard),
        defaults,
    )


def add_train(p: argparse.ArgumentParser) -> None:
    from gevbev_core.model.gevbev import VARIANTS
    from gevbev_core.model.networks import NETWORKS

    p.description = (
        "Trains on every (frame, CAV) of the scenarios under --data (a split or a "
        "scenario folder), epoch after epoch, or on fresh synthetic towns generated while it "
        "trains (--stream carla | material | carla,material: the sensor mix); checkpoints to "
        "--out every --checkpoint-minutes and resumes from it exactly (same settings). --stage "
        "two trains the stage-two RoI head on the frozen stage one of --init and writes the "
        "whole model to --out. --stage heads trains fresh --variant road and object heads "
        "(gevbev, evibev, bev) on the frozen rest of --init: the head ablation. Under "
        "`torchrun --nproc-per-node N` each process trains 1/N of every batch "
        "(gradients averaged over the processes: gloo on the CPU, nccl with --device cuda)."
    )
    p.add_argument("--stage", default="one", choices=("one", "two", "heads"))
    p.add_argument(
        "--init",
        type=Path,
        help="the trained checkpoint to build on: stage two / heads (required), stage one "
        "(optional: continue from its weights, network and variant; fine-tuning)",
    )
    p.add_argument("--every", type=int, default=1, help="stage two: every k-th frame")
    p.add_argument("--data", type=Path, default=None, help="OPV2V-format split or scenario")
    p.add_argument(
        "--stream",
        default=None,
        choices=("carla", "material", "carla,material"),
        help="train on fresh synthetic towns of these sensors instead of --data",
    )
    p.add_argument(
        "--stream-beams",
        default=None,
        choices=("64", "32", "64,32"),
        help="--stream: the LiDARs' beam counts, one drawn per town (default 64)",
    )
    p.add_argument("--variant", default="gevbev", choices=VARIANTS)
    p.add_argument(
        "--fresh-heads",
        action="store_true",
        help="stage one: --init's backbone and detector with new, untrained --variant map heads, "
        "all trained (the ablation at equal budget; gevbev-nofs drops free-space points)",
    )
    p.add_argument("--out", type=Path, required=True, help="checkpoint file (.pt)")
    p.add_argument("--epochs", type=float, default=10, help="--data: epochs, unless --steps")
    p.add_argument("--steps", type=int, default=None, help="optimizer steps of the whole run")
    p.add_argument("--batch-size", type=int, default=None, help="samples per step, all ranks")
    p.add_argument("--micro-batch", type=int, default=None, help="samples per forward pass")
    p.add_argument("--lr", type=float, default=None)
    p.add_argument(
        "--annealing",
        type=float,
        default=None,
        help="fraction of the run over which the KL weight rises to 1 (default 1: the whole "
        "run; small when fine-tuning a model trained with it)",
    )
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--workers", type=int, default=1, help="data loading processes")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch CPU threads (default 1: a second one cost ~40 %% more CPU per sample and "
        "bought no wall time on a 2-core VM, docs/benchmarks/bench_train.md; use the other "
        "core with --workers or a second torchrun process)",
    )
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument("--log-every", type=int, default=None, help="steps between progress lines")
    p.add_argument("--checkpoint-minutes", type=float, default=None, help="default 10")
    p.add_argument(
        "--stop-after-steps",
        type=int,
        default=None,
        help="checkpoint and stop after this many steps of this invocation (resume later)",
    )
    p.add_argument(
        "--stop-after-minutes",
        type=float,
        default=None,
        help="checkpoint and stop after this long (resume later with the same command)",
    )
    p.add_argument(
        "--stop-after-cpu-hours",
        type=float,
        default=None,
        help="checkpoint and stop once the run's CPU time (all invocations and processes, "
        "as its checkpoint counts it) reaches this: an exact budget",
    )
    p.add_argument(
        "--network",
        default="fast",
        choices=NETWORKS,
        help="stage one: fast (the shipped weights' CPU backbone), lite (0.4 m voxels, "
        "faster), paper (the paper's U-Net widths, slower); gevbev_core/model/networks.py",
    )
    p.set_defaults(handler=_cmd_train)


def _parse_noise(text: str) -> tuple[float, float]:
    try:
        t, r = (float(v) for v in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--loc-noise wants T_STD,R_STD, got {text!r}") from exc
    if t < 0 or r < 0:
        raise argparse.ArgumentTypeError("--loc-noise sigmas must be >= 0")
    return t, r


def _with_model(
    command: str, ckpt: Path | None, job: Callable[[Any], Any], head_precision: str = "fp32"
) -> Any:
    """job(model) with the checkpoint (the shipped weights by default), after printing how it
    was trained, in a process that keeps freed memory as cav_node (fewer page faults per
    frame); a GevbevError is printed as `gevbev COMMAND: ...` and gives None."""
    from gevbev_core.errors import GevbevError
    from gevbev_core.memory import keep_freed_memory
    from gevbev_core.model.checkpoint import checkpoint_summary, load_checkpoint
    from gevbev_ros.weights import DEFAULT_WEIGHTS

    keep_freed_memory()
    try:
        path = ckpt or DEFAULT_WEIGHTS
        model, state = load_checkpoint(path)
        print(f"checkpoint {path}: {_fmt_summary(checkpoint_summary(state))}")
        model.set_head_precision(head_precision)
        return job(model)
    except GevbevError as exc:
        print(f"gevbev {command}: {exc}", file=sys.stderr)
        return None


def _fmt_summary(summary: dict[str, Any]) -> str:
    """One line of checkpoint_summary: what is recorded, "n/a" where it is not."""
    keys = ("stage", "variant", "step", "samples_seen", "towns_seen", "cpu_hours")
    text = ", ".join(f"{k} {'n/a' if summary.get(k) is None else summary[k]}" for k in keys)
    if "init" in summary:
        text += f"; built on ({_fmt_summary(summary['init'])})"
    return text


def _write_json(path: Path, data: object) -> str:
    """The JSON text of data (strict: NaN must have become null), written to path."""
    text = json.dumps(data, indent=1, allow_nan=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text + "\n")
    return text


def _cmd_eval(args: argparse.Namespace) -> int:
    from gevbev_core.eval.run import evaluate, loc_noise_sweep

    def job(model: Any) -> object:
        common: dict[str, Any] = {
            "res": args.res,
            "max_frames": args.max_frames,
            "every": args.every,
            "plots_dir": args.plots,
            "threads": args.threads,
        }
        # unset: evaluate's own defaults (the CLI imports no torch before a command runs)
        for key in ("score_threshold", "bootstrap"):
            if getattr(args, key) is not None:
                common[key] = getattr(args, key)
        if args.loc_noise_sweep:
            return loc_noise_sweep(args.data, model, **common)
        return evaluate(args.data, model, loc_noise=args.loc_noise, **common)

    result = _with_model("eval", args.ckpt, job, args.head_precision)
    if result is None:
        return 1
    text = _write_json(args.json, result) if args.json else json.dumps(result, indent=1)
    if isinstance(result, dict):
        _print_eval(result)
    else:
        print(text)
    return 0


def _print_eval(r: dict[str, Any]) -> None:
    def fmt(v: object) -> str:
        return "  n/a" if v is None else f"{v:5.1f}" if isinstance(v, float) else str(v)

    def ci(part: dict[str, Any], key: str) -> str:
        lo_hi = part.get(key)
        if not lo_hi or None in lo_hi:
            return fmt(part.get(key[: -len("_ci95")]))
        return f"{fmt(part[key[: -len('_ci95')]])} [{lo_hi[0]:.1f}, {lo_hi[1]:.1f}]"

    boot = r["protocol"]["bootstrap"]["samples"]
    print(
        f"{r['variant']} on {r['frames']} frames of split {r['split']} at {r['res']} m "
        f"(pooled over frames; [95 % bootstrap interval over frames, B = {boot}]):"
    )
    print(f"{'':22}{'fused':>24}{'ego only':>24}")
    e = r["ego_only"]
    for layer in ("road", "object"):
        for key in ("iou_all", "iou_obs"):
            name = f"{layer} {key}"
            print(f"{name:22}{ci(r[layer], key + '_ci95'):>24}{ci(e[layer], key + '_ci95'):>24}")
        for key, what in (
            ("iou_all_frame_mean", "iou_all frame mean"),
            ("iou_all_ceiling", "iou_all ceiling"),
        ):
            print(f"{layer + ' ' + what:22}{fmt(r[layer][key]):>24}{fmt(e[layer][key]):>24}")
        for key, what in (
            ("calibration_offset", "calib. offset"),
            ("calibration_offset_weighted", "calib. off. weighted"),
        ):
            off, off_e = _fmt_off(r[layer][key]), _fmt_off(e[layer][key])
            print(f"{layer + ' ' + what:22}{off:>24}{off_e:>24}")
    det, det_e = r["detection"], e["detection"]
    for key in ("ap30", "ap50", "ap70"):
        name = f"AP {key[2:]} % global"
        print(f"{name:22}{ci(det, key + '_ci95'):>24}{ci(det_e, key + '_ci95'):>24}")
    for key in ("ap30", "ap50", "ap70"):
        one, one_e = fmt(det["opencood_default"][key]), fmt(det_e["opencood_default"][key])
        print(f"{'AP ' + key[2:] + ' % OpenCOOD':22}{one:>24}{one_e:>24}")
    if "stage_one" in det:  # the boxes above are stage two's; its input, stage one:
        for key in ("ap30", "ap50", "ap70"):
            one, one_e = fmt(det["stage_one"][key]), fmt(det_e["stage_one"][key])
            print(f"{'AP ' + key[2:] + ' % stage 1':22}{one:>24}{one_e:>24}")
    print(f"boxes with stage-one score > {r['protocol']['detection']['score_threshold']}")


def _fmt_off(v: object) -> str:
    return "  n/a" if v is None else f"{v:.3f}"


def add_eval(p: argparse.ArgumentParser) -> None:
    p.description = "DATA: a split folder of scenarios or one scenario folder."
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--ckpt", type=Path, default=None, help="checkpoint (default: shipped weights)")
    p.add_argument("--res", type=float, default=0.4, help="evaluation grid resolution (m)")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--plots", type=Path, default=None, help="folder for PNG figures")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--every", type=int, default=1, help="every k-th frame of each scenario")
    p.add_argument(
        "--loc-noise",
        type=_parse_noise,
        default=(0.0, 0.0),
        metavar="T_STD,R_STD",
        help="localization noise on the cooperative poses (m, deg)",
    )
    p.add_argument(
        "--loc-noise-sweep",
        action="store_true",
        help="sweep 0..0.5 m / 0..1 deg instead (plot loc_noise.png into --plots)",
    )
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument(
        "--score-threshold",
        type=float,
        default=None,
        help="stage-one score (sigmoid(cls)) above which boxes enter the PR curves (default: "
        "the evaluation's EVAL_SCORE_THRESHOLD, as low as OpenCOOD's configs; the nodes keep "
        "the model's own)",
    )
    p.add_argument(
        "--bootstrap",
        type=int,
        default=None,
        help="resampled sets of frames behind the 95 %% intervals (default: "
        "BOOTSTRAP_SAMPLES; 0: none)",
    )
    p.add_argument(
        "--head-precision",
        default="fp32",
        choices=("fp32", "bf16"),
        help="distribution heads' dense convs (bf16: faster on CPUs with native bfloat16)",
    )
    p.set_defaults(handler=_cmd_eval)


def _cmd_cpm_sweep(args: argparse.Namespace) -> int:
    from gevbev_core.eval.cpm_sweep import HD_MAP_SOURCE, cpm_sweep, plot_cpm_sweep

    records = _with_model(
        "cpm-sweep",
        args.ckpt,
        lambda model: cpm_sweep(
            args.data,
            model,
            max_frames=args.max_frames,
            every=args.every,
            u_coop=args.u_coop,
            threads=args.threads,
        ),
    )
    if records is None:
        return 1
    _write_json(args.json, records)
    if args.plot:
        plot_cpm_sweep(records, args.plot)
    print(
        f"{'layer':<7}{'strategy':<9}{'u_ego':>6}{'paper B':>11}{'compact B':>11}"
        f"{'share-all B':>13}{'IoU_all':>9}{'share-all IoU':>15}{'on map':>8}"
    )
    for r in records:
        iou, iou_sa, iou_map = (
            "n/a" if r[k] is None else f"{r[k]:.1f}"
            for k in ("iou_all", "iou_all_share_all", "iou_all_share_all_on_map")
        )
        print(
            f"{r['layer']:<7}{r['strategy']:<9}{r['u_ego']:>6.1f}{r['bytes_paper']:>11,.0f}"
            f"{r['bytes_compact']:>11,.0f}{r['bytes_share_all']:>13,.0f}{iou:>9}{iou_sa:>15}"
            f"{iou_map:>8}"
        )
    print(
        f"strategy road: the HD map is the {HD_MAP_SOURCE} (an oracle); 'on map' = share-all "
        "restricted to the same map cells"
    )
    return 0


def add_cpm_sweep(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--ckpt", type=Path, default=None, help="checkpoint (default: shipped weights)")
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--plot", type=Path, default=None, help="PNG of the sweep")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--every", type=int, default=1, help="every k-th frame of each scenario")
    p.add_argument("--u-coop", type=float, default=1.0)
    p.add_argument("--threads", type=int, default=1)
    p.set_defaults(handler=_cmd_cpm_sweep)


#: name -> (one-line help, the function adding its arguments): gevbev_ros.cli's table
COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None]]] = {
    "train": (
        "train a GevBEV model (stage one, stage two or map heads); torchrun: data-parallel",
        add_train,
    ),
    "eval": (
        "evaluate a checkpoint: IoU_all/IoU_obs, calibration, AP (ego-only and fused)",
        add_eval,
    ),
    "cpm-sweep": (
        "CPM bytes and fused IoU against the ego's uncertainty threshold (paper figure)",
        add_cpm_sweep,
    ),
}
