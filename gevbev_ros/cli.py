"""`gevbev`: one command line with subcommands (run, synth, convert, demo, ...)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

Handler = Callable[[argparse.Namespace], int]


def _cmd_run(args: argparse.Namespace) -> int:
    from gevbev_ros.launcher import ExecutableNotFoundError, exec_executable

    try:
        exec_executable(args.package, args.executable, args.args)
    except ExecutableNotFoundError as exc:
        print(f"gevbev run: {exc}", file=sys.stderr)
        return 2
    return 0  # not reached: exec replaces this process


def _add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="run a package executable like `ros2 run` (found through the ament index)",
        description="gevbev run [PACKAGE] EXECUTABLE [args ...] [--ros-args ...]; "
        "PACKAGE defaults to gevbev_ros.",
    )
    p.add_argument("package_or_executable")
    p.add_argument("args", nargs=argparse.REMAINDER)
    p.set_defaults(handler=_cmd_run_dispatch)


def _cmd_run_dispatch(args: argparse.Namespace) -> int:
    # `gevbev run cav_node ...` and `gevbev run gevbev_ros cav_node ...` both work.
    first = args.package_or_executable
    rest = list(args.args)
    if rest and not rest[0].startswith("-") and first in _ament_packages():
        args.package, args.executable, args.args = first, rest[0], rest[1:]
    else:
        args.package, args.executable, args.args = "gevbev_ros", first, rest
    return _cmd_run(args)


def _ament_packages() -> set[str]:
    from ament_index_python.packages import get_packages_with_prefixes

    from gevbev_ros.rosenv import ensure_ament_prefix

    ensure_ament_prefix()
    return set(get_packages_with_prefixes())


def _cmd_synth(args: argparse.Namespace) -> int:
    from gevbev_core.data.synth import generate

    paths = generate(
        args.out,
        scenarios=args.scenarios,
        frames=args.frames,
        cavs=args.cavs,
        seed=args.seed,
        beams=args.beams,
        split=args.split,
        points_format=args.points,
        progress=not args.quiet,
    )
    print(f"gevbev synth: wrote {len(paths)} scenario(s) under {args.out / args.split}")
    return 0


def _add_synth(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "synth",
        help="generate synthetic scenes in the OPV2V on-disk format",
        description="Procedural towns, traffic and ray-cast LiDAR written as OPV2V scenarios "
        "(<out>/<split>/<scenario>/<cav>/<ts>.pcd|.bin|.yaml|_bev.png, hd_map.png).",
    )
    p.add_argument("--out", type=Path, required=True, help="dataset root folder")
    p.add_argument("--scenarios", type=int, default=1)
    p.add_argument("--frames", type=int, default=20, help="frames per scenario (10 Hz)")
    p.add_argument("--cavs", type=int, default=3, choices=range(2, 6), metavar="2..5")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--beams", type=int, default=64, choices=(32, 64))
    p.add_argument("--split", default="train", choices=("train", "validate", "test"))
    p.add_argument("--points", default="pcd", choices=("pcd", "bin"), help="point file format")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(handler=_cmd_synth)


def _cmd_convert(args: argparse.Namespace) -> int:
    from gevbev_core.errors import DataFormatError
    from gevbev_ros.convert import convert

    try:
        report = convert(
            args.scenario,
            args.out,
            fmt=args.format,
            skip_bad=args.skip_bad,
            compress=not args.no_compress,
            max_frames=args.max_frames,
            crop=args.crop,
            progress=not args.quiet,
        )
    except (DataFormatError, FileExistsError) as exc:
        print(f"gevbev convert: {exc}", file=sys.stderr)
        return 1
    rate = report.frames / report.seconds if report.seconds else float("inf")
    print(
        f"gevbev convert: {report.frames} frames, {report.messages} messages, "
        f"{report.bytes / 1e6:.1f} MB of CDR -> {report.bag} in {report.seconds:.1f} s "
        f"({rate:.1f} frames/s)"
    )
    for index, reason in report.skipped:
        print(f"  skipped frame {index:06d}: {reason}")
    return 0


def _add_convert(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "convert",
        help="convert an OPV2V / V2V4Real scenario folder to a rosbag2 MCAP bag",
        description="Writes a rosbag2 directory (metadata.yaml + .mcap with embedded schemas, "
        "zstd chunks). Nothing is left at --out if it fails.",
    )
    p.add_argument("scenario", type=Path, help="scenario folder (<split>/<scenario>)")
    p.add_argument("--out", type=Path, required=True, help="bag directory to create")
    p.add_argument("--format", default="opv2v", choices=("opv2v", "v2v4real"))
    p.add_argument("--skip-bad", action="store_true", help="skip unreadable frames, report them")
    p.add_argument("--max-frames", type=int, default=None, help="convert only the first N")
    p.add_argument("--no-compress", action="store_true", help="no zstd chunk compression")
    p.add_argument(
        "--crop", type=float, default=None, metavar="M", help="keep points with |x|,|y| <= M m"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(handler=_cmd_convert)


def _cmd_demo(args: argparse.Namespace) -> int:
    from gevbev_ros.demo import DemoConfig, DemoError, print_table, run_demo

    config = DemoConfig(
        bag=args.bag,
        rate=args.rate,
        checkpoint=args.checkpoint,
        cavs=tuple(args.cavs) if args.cavs else None,
        json_out=args.json,
        deadline_ms=args.deadline_ms,
        echo=args.verbose,
        kill=(args.kill_cav, args.kill_after) if args.kill_cav else None,
    )
    print(f"gevbev demo: replaying {config.bag} over DDS (separate processes, loopback) ...")
    try:
        result = run_demo(config)
    except DemoError as exc:
        print(f"gevbev demo: {exc}", file=sys.stderr)
        return 1
    print_table(result)
    return 0


def _add_demo(sub: argparse._SubParsersAction) -> None:
    from gevbev_ros.demo import SAMPLE_BAG

    p = sub.add_parser(
        "demo",
        help="run the main job on a bag over DDS and print the byte table",
        description="Starts bag_play, one cav_node per CAV, the ego_node and the cpm_meter as "
        "separate processes on their own DDS domain (loopback only), replays the bag, stops "
        "everything and prints the CPM byte table, IoUs and latencies.",
    )
    p.add_argument("--bag", type=Path, default=SAMPLE_BAG, help="rosbag2 directory")
    p.add_argument(
        "--rate",
        type=float,
        default=0.05,
        help="replay speed (default 0.05: every CAV's model runs on one shared 2-core CPU here)",
    )
    p.add_argument("--cavs", nargs="+", default=None, help="CAV ids (first = ego)")
    p.add_argument("--checkpoint", type=Path, default=None, help="model (default: shipped)")
    p.add_argument(
        "--deadline-ms",
        type=float,
        default=5000.0,
        help="CPM response deadline (the nodes' default is 50 ms; all vehicles share this CPU)",
    )
    p.add_argument("--json", type=Path, default=None, help="write the results as JSON")
    p.add_argument("--kill-cav", default=None, help="fault injection: SIGKILL this cav_node")
    p.add_argument("--kill-after", type=float, default=3.0, help="... this many s into the bag")
    p.add_argument("--verbose", action="store_true", help="echo the processes' output")
    p.set_defaults(handler=_cmd_demo)


def _cmd_train(args: argparse.Namespace) -> int:
    from gevbev_core.errors import GevbevError
    from gevbev_core.model.gevbev import ModelConfig
    from gevbev_core.train.loop import TrainConfig, train

    if args.stage == "two":
        return _train_stage_two(args)
    model = ModelConfig.for_variant(args.variant, paper_backbone=args.paper_backbone)
    config = TrainConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        workers=args.workers,
        max_steps=args.max_steps,
        threads=args.threads,
        device=args.device,
    )
    try:
        train(args.data, args.out, model, config)
    except GevbevError as exc:
        print(f"gevbev train: {exc}", file=sys.stderr)
        return 1
    return 0


def _train_stage_two(args: argparse.Namespace) -> int:
    from gevbev_core.errors import GevbevError
    from gevbev_core.train.stage_two import StageTwoConfig, train_stage_two

    if args.init is None:
        print("gevbev train: --stage two needs --init STAGE_ONE_CKPT", file=sys.stderr)
        return 2
    config = StageTwoConfig(
        steps=args.max_steps or 2000,
        batch_size=args.batch_size,
        lr=args.lr,
        seed=args.seed,
        threads=args.threads,
        every=args.every,
    )
    try:
        train_stage_two(args.data, args.init, args.out, config)
    except GevbevError as exc:
        print(f"gevbev train: {exc}", file=sys.stderr)
        return 1
    return 0


def _add_train(sub: argparse._SubParsersAction) -> None:
    from gevbev_core.model.gevbev import VARIANTS

    p = sub.add_parser(
        "train",
        help="train a GevBEV model on OPV2V-format scenarios",
        description="Trains on every (frame, CAV) of the scenarios under --data (a split or a "
        "scenario folder); checkpoints to --out every 200 steps and resumes from it. "
        "--stage two trains the stage-two RoI head on the frozen stage one of --init "
        "(--max-steps steps, default 2000) and writes the whole model to --out.",
    )
    p.add_argument("--stage", default="one", choices=("one", "two"))
    p.add_argument("--init", type=Path, help="stage two: the trained stage-one checkpoint")
    p.add_argument("--every", type=int, default=1, help="stage two: every k-th frame")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--variant", default="gevbev", choices=VARIANTS)
    p.add_argument("--out", type=Path, required=True, help="checkpoint file (.pt)")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--max-steps", type=int, default=0, help="stop after N steps (0: no cap)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=1, help="data loading processes")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument(
        "--paper-backbone", action="store_true", help="the paper's U-Net widths (slower)"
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


def _cmd_eval(args: argparse.Namespace) -> int:
    import json

    from gevbev_core.errors import GevbevError
    from gevbev_core.eval.run import evaluate, loc_noise_sweep
    from gevbev_core.train.loop import load_checkpoint
    from gevbev_ros.weights import DEFAULT_WEIGHTS

    ckpt = args.ckpt or DEFAULT_WEIGHTS
    try:
        model, _ = load_checkpoint(ckpt)
        if args.loc_noise_sweep:
            result: object = loc_noise_sweep(
                args.data,
                model,
                res=args.res,
                max_frames=args.max_frames,
                plots_dir=args.plots,
                threads=args.threads,
            )
        else:
            result = evaluate(
                args.data,
                model,
                res=args.res,
                max_frames=args.max_frames,
                loc_noise=args.loc_noise,
                plots_dir=args.plots,
                threads=args.threads,
            )
    except GevbevError as exc:
        print(f"gevbev eval: {exc}", file=sys.stderr)
        return 1
    text = json.dumps(result, indent=1, allow_nan=False)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    if isinstance(result, dict):
        _print_eval(result)
    else:
        print(text)
    return 0


def _print_eval(r: dict[str, Any]) -> None:
    def fmt(v: object) -> str:
        return "  n/a" if v is None else f"{v:5.1f}" if isinstance(v, float) else str(v)

    print(f"{r['variant']} on {r['frames']} frames at {r['res']} m:")
    print(f"{'':18}{'fused':>22}{'ego only':>22}")
    for layer in ("road", "object"):
        for key in ("iou_all", "iou_obs"):
            fused, ego = fmt(r[layer][key]), fmt(r["ego_only"][layer][key])
            print(f"{layer + ' ' + key:18}{fused:>22}{ego:>22}")
        off = r[layer]["calibration_offset"]
        off_e = r["ego_only"][layer]["calibration_offset"]
        print(f"{layer + ' calib. offset':18}{fmt_off(off):>22}{fmt_off(off_e):>22}")
    for key in ("ap30", "ap50", "ap70"):
        print(
            f"{'AP ' + key[2:] + ' %':18}{fmt(r['detection'][key]):>22}"
            f"{fmt(r['ego_only']['detection'][key]):>22}"
        )


def fmt_off(v: object) -> str:
    return "  n/a" if v is None else f"{v:.3f}"


def _add_eval(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval",
        help="evaluate a checkpoint: IoU_all/IoU_obs, calibration, AP (ego-only and fused)",
        description="DATA: a split folder of scenarios or one scenario folder.",
    )
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--ckpt", type=Path, default=None, help="checkpoint (default: shipped weights)")
    p.add_argument("--res", type=float, default=0.4, help="evaluation grid resolution (m)")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--plots", type=Path, default=None, help="folder for PNG figures")
    p.add_argument("--max-frames", type=int, default=None)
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
    p.set_defaults(handler=_cmd_eval)


def _cmd_cpm_sweep(args: argparse.Namespace) -> int:
    import json

    from gevbev_core.errors import GevbevError
    from gevbev_core.eval.cpm_sweep import cpm_sweep, plot_cpm_sweep
    from gevbev_core.train.loop import load_checkpoint
    from gevbev_ros.weights import DEFAULT_WEIGHTS

    try:
        model, _ = load_checkpoint(args.ckpt or DEFAULT_WEIGHTS)
        records = cpm_sweep(
            args.data,
            model,
            max_frames=args.max_frames,
            u_coop=args.u_coop,
            threads=args.threads,
        )
    except GevbevError as exc:
        print(f"gevbev cpm-sweep: {exc}", file=sys.stderr)
        return 1
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(records, indent=1) + "\n")
    if args.plot:
        plot_cpm_sweep(records, args.plot)
    print(
        f"{'layer':<7}{'strategy':<9}{'u_ego':>6}{'paper B':>11}{'compact B':>11}"
        f"{'share-all B':>13}{'IoU_all':>9}{'share-all IoU':>15}"
    )
    for r in records:
        iou = "n/a" if r["iou_all"] is None else f"{r['iou_all']:.1f}"
        iou_sa = "n/a" if r["iou_all_share_all"] is None else f"{r['iou_all_share_all']:.1f}"
        print(
            f"{r['layer']:<7}{r['strategy']:<9}{r['u_ego']:>6.1f}{r['bytes_paper']:>11,.0f}"
            f"{r['bytes_compact']:>11,.0f}{r['bytes_share_all']:>13,.0f}{iou:>9}{iou_sa:>15}"
        )
    return 0


def _add_cpm_sweep(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "cpm-sweep",
        help="CPM bytes and fused IoU against the ego's uncertainty threshold (paper figure)",
    )
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--ckpt", type=Path, default=None, help="checkpoint (default: shipped weights)")
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--plot", type=Path, default=None, help="PNG of the sweep")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--u-coop", type=float, default=1.0)
    p.add_argument("--threads", type=int, default=1)
    p.set_defaults(handler=_cmd_cpm_sweep)


def _cmd_bench(args: argparse.Namespace) -> int:
    from gevbev_ros.rosenv import REPO_ROOT

    if not (REPO_ROOT / "benchmarks" / "bench_model.py").is_file():
        print(
            "gevbev bench: needs the source tree (benchmarks/ is not installed)", file=sys.stderr
        )
        return 2
    sys.path.insert(0, str(REPO_ROOT))
    from benchmarks.bench_model import main as bench_main

    rest = list(args.args)
    if args.json:
        rest += ["--json", str(args.json)]
    return bench_main(rest)


def _add_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench",
        help="per-frame latency of one CAV's forward pass by stage (benchmarks/bench_model.py)",
    )
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("args", nargs=argparse.REMAINDER, help="--ckpt, --beams, --runs, --threads")
    p.set_defaults(handler=_cmd_bench)


SUBCOMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [
    _add_run,
    _add_synth,
    _add_convert,
    _add_train,
    _add_eval,
    _add_cpm_sweep,
    _add_bench,
    _add_demo,
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gevbev",
        description="GevBEV cooperative perception: evidential BEV maps over ROS 2.",
    )
    sub = parser.add_subparsers(title="commands", metavar="COMMAND", required=True)
    for add in SUBCOMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    import os

    # before torch loads OpenMP: busy-waiting threads are many times slower on shared cores
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    args = build_parser().parse_args(argv)
    handler: Handler = args.handler
    return handler(args)


if __name__ == "__main__":
    sys.exit(main())
