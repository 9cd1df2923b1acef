"""`gevbev`: one command line with subcommands (run, synth, convert, demo, ...)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from gevbev_ros.cli_keys import add_keys
from gevbev_ros.cli_model import COMMANDS as MODEL_COMMANDS
from gevbev_ros.link.profile import HEARTBEAT_MS

Handler = Callable[[argparse.Namespace], int]


def _cmd_run(args: argparse.Namespace) -> int:
    from gevbev_ros.launcher import ExecutableNotFoundError, exec_executable

    try:
        exec_executable(args.package, args.executable, args.args)
    except ExecutableNotFoundError as exc:
        print(f"gevbev run: {exc}", file=sys.stderr)
        return 2
    return 0  # not reached: exec replaces this process


def _add_run(p: argparse.ArgumentParser) -> None:
    p.description = (
        "gevbev run [PACKAGE] EXECUTABLE [args ...] [--ros-args ...]; "
        "PACKAGE defaults to gevbev_ros."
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
        lidar=args.lidar,
        split=args.split,
        points_format=args.points,
        progress=not args.quiet,
    )
    print(f"gevbev synth: wrote {len(paths)} scenario(s) under {args.out / args.split}")
    return 0


def _add_synth(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Procedural towns, traffic and ray-cast LiDAR written as OPV2V scenarios "
        "(<out>/<split>/<scenario>/<cav>/<ts>.pcd|.bin|.yaml|_bev.png, hd_map.png)."
    )
    p.add_argument("--out", type=Path, required=True, help="dataset root folder")
    p.add_argument("--scenarios", type=int, default=1)
    p.add_argument("--frames", type=int, default=20, help="frames per scenario (10 Hz)")
    p.add_argument("--cavs", type=int, default=3, choices=range(2, 6), metavar="2..5")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--beams", type=int, default=64, choices=(32, 64))
    p.add_argument(
        "--lidar",
        default="carla",
        choices=("carla", "material"),
        help="sensor model: CARLA's ray-cast LiDAR as OPV2V recorded it (intensity from "
        "distance alone; default) or the material model of a real sensor (intensity from "
        "reflectivity and incidence, e.g. V2V4Real)",
    )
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
    for cav, (metres, degrees) in sorted(report.base_link_offset.items()):
        if max(metres, degrees) > 1e-6:
            print(
                f"  CAV {cav}: /tf base_link up to {metres:.3f} m, {degrees:.2f} deg from the "
                "recorded vehicle pose (its LiDAR mount is not rigid in the data; map -> lidar "
                "is the recorded LiDAR pose)"
            )
    return 0


def _add_convert(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Writes a rosbag2 directory (metadata.yaml + .mcap with embedded schemas, "
        "zstd chunks). Nothing is left at --out if it fails."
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
        security=args.security,
        keys_dir=args.keys,
    )
    if args.link is not None:
        return _demo_on_link(args, config)
    print(f"gevbev demo: replaying {config.bag} over DDS (separate processes, loopback) ...")
    try:
        result = run_demo(config)
    except DemoError as exc:
        print(f"gevbev demo: {exc}", file=sys.stderr)
        return 1
    print_table(result)
    return 0


def _demo_on_link(args: argparse.Namespace, config: Any) -> int:
    """`gevbev demo --link RATE[,loss=P]`: exit 2 where the link cannot be made."""
    from gevbev_ros.demo import DemoError
    from gevbev_ros.link.netns import LinkError, parse_link, preflight
    from gevbev_ros.link.stack import LinkDemoConfig, print_link_table, run_link_demo

    try:
        spec = parse_link(args.link)
    except ValueError as exc:
        print(f"gevbev demo: {exc}", file=sys.stderr)
        return 2
    if args.kill_cav or args.rate is not None:
        print("gevbev demo: --link replays lock-step; --kill-cav and --rate do not apply",
              file=sys.stderr)  # fmt: skip
        return 2
    try:
        preflight()
    except LinkError as exc:
        print(f"gevbev demo --link: {exc}", file=sys.stderr)
        return 2
    link = LinkDemoConfig(
        spec,
        packet_bytes=args.packet_bytes,
        heartbeat_ms=args.heartbeat_ms,
        modes=tuple(args.modes),
        reliability=args.cpm_reliability,
        adaptive=args.adaptive_budget,
    )
    print(
        f"gevbev demo: replaying {config.bag}, every vehicle its own network namespace on a "
        f"{spec.rate_mbit:g} Mbit/s link with {100 * spec.loss:g} % loss ..."
    )
    try:
        result = run_link_demo(config, link)
    except (DemoError, LinkError) as exc:
        print(f"gevbev demo --link: {exc}", file=sys.stderr)
        return 1
    print_link_table(result)
    return 0


def _add_demo(p: argparse.ArgumentParser) -> None:
    from gevbev_ros.demo import MODES, SAMPLE_BAG

    p.description = (
        "Starts bag_play, one cav_node per CAV, the ego_node and the cpm_meter as "
        "separate processes on their own DDS domain (loopback only), replays the bag, stops "
        "everything and prints the CPM byte table, IoUs and latencies."
    )
    p.add_argument("--bag", type=Path, default=SAMPLE_BAG, help="rosbag2 directory")
    p.add_argument(
        "--rate",
        type=float,
        default=None,
        help="replay at this multiple of the recorded speed (clouds the models cannot keep up "
        "with are dropped); default: lock-step, each frame after the nodes finished the last",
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
    p.add_argument(
        "--security",
        choices=("off", "sign", "enforce"),
        default="enforce",
        help="signed CPMs (docs/security.md): enforce refuses what fails the checks",
    )
    p.add_argument(
        "--keys", type=Path, default=None, help="key store (default: a new demo CA per run)"
    )
    p.add_argument("--verbose", action="store_true", help="echo the processes' output")
    p.add_argument(
        "--link",
        default=None,
        metavar="RATE[,loss=P]",
        help="every vehicle its own network namespace on a radio link shaped to RATE (e.g. "
        "27mbit, 6mbit) dropping the fraction P of UDP packets per receiver; needs root; one "
        "pass over the bag per mode",
    )
    p.add_argument(
        "--modes", nargs="+", default=list(MODES), choices=MODES, help="with --link: the passes"
    )
    p.add_argument(
        "--packet-bytes",
        type=int,
        default=1400,
        help="with --link: the largest DDS datagram (Fast DDS maxMessageSize); default 1,400 "
        "(a V2X radio's payload: a lost packet costs a packet); 65500: the DDS default, whose "
        "64 KB datagrams IP cuts into ~44 packets, any one lost losing the datagram",
    )
    p.add_argument(
        "--heartbeat-ms",
        type=int,
        default=HEARTBEAT_MS,
        help=f"with --link: reliable writers' heartbeat period (default {HEARTBEAT_MS}; Fast "
        "DDS' own is 3 s): how soon a receiver hears of a lost fragment and asks for it again",
    )
    p.add_argument(
        "--cpm-reliability",
        choices=("reliable", "best_effort"),
        default="reliable",
        help="with --link: QoS of CPM requests and responses (lifespan = the deadline)",
    )
    p.add_argument(
        "--adaptive-budget",
        action="store_true",
        help="with --link: rate-adaptive answers (the ego's byte budget per response)",
    )
    p.set_defaults(handler=_cmd_demo)


def _cmd_link_study(args: argparse.Namespace) -> int:
    from gevbev_ros.demo import DemoConfig, DemoError
    from gevbev_ros.link.netns import LinkError, preflight
    from gevbev_ros.link.study import run_study, study_cells

    try:
        preflight()
    except LinkError as exc:
        print(f"gevbev link-study: {exc}", file=sys.stderr)
        return 2
    try:
        cells = study_cells(args.rates, [p / 100 for p in args.losses], args.modes, args.variants)
    except ValueError as exc:
        print(f"gevbev link-study: {exc}", file=sys.stderr)
        return 2
    config = DemoConfig(bag=args.bag, deadline_ms=args.deadline_ms, echo=args.verbose)
    print(f"gevbev link-study: {len(cells)} passes of the link demo on {config.bag} ...")
    try:
        run_study(config, cells, args.json, args.plot)
    except (DemoError, LinkError) as exc:
        print(f"gevbev link-study: {exc}", file=sys.stderr)
        return 1
    print(f"gevbev link-study: wrote {args.json}" + (f" and {args.plot}" if args.plot else ""))
    return 0


def _add_link_study(p: argparse.ArgumentParser) -> None:
    from gevbev_ros.demo import MODES, SAMPLE_BAG

    p.description = (
        "One pass of `gevbev demo --link` per rate x loss x mode (deadline 100 ms) "
        "and CPM_all variants (rate-adaptive answers, best-effort QoS, 64 KB DDS datagrams); "
        "JSON rows and a PNG of latency and deadline met."
    )
    p.add_argument("--json", type=Path, required=True, help="rows, rewritten after each pass")
    p.add_argument("--plot", type=Path, default=None, help="PNG: latency, deadline met vs loss")
    p.add_argument("--bag", type=Path, default=SAMPLE_BAG, help="rosbag2 directory")
    p.add_argument("--rates", type=float, nargs="+", default=[27.0, 12.0, 6.0], help="Mbit/s")
    p.add_argument("--losses", type=float, nargs="+", default=[0, 5, 10, 20], help="percent")
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    p.add_argument(
        "--variants",
        nargs="*",
        default=["adaptive", "best_effort", "dds_64k"],
        help="CPM_all variants beside the grid (none: the grid only)",
    )
    p.add_argument("--deadline-ms", type=float, default=100.0)
    p.add_argument("--verbose", action="store_true", help="echo the processes' output")
    p.set_defaults(handler=_cmd_link_study)


def _bench(argv: list[str]) -> int:
    """`gevbev bench ARGS`: benchmarks/bench_model.py's own command line, ARGS as they are."""
    from gevbev_ros.rosenv import REPO_ROOT

    if not (REPO_ROOT / "benchmarks" / "bench_model.py").is_file():
        print(
            "gevbev bench: needs the source tree (benchmarks/ is not installed)", file=sys.stderr
        )
        return 2
    sys.path.insert(0, str(REPO_ROOT))
    from benchmarks.bench_model import main as bench_main

    return bench_main(argv)


def _add_bench(p: argparse.ArgumentParser) -> None:
    # main() hands `gevbev bench ...` to _bench before parsing: this is for the listing only
    p.add_argument("args", nargs=argparse.REMAINDER, help="see gevbev bench --help")


#: name -> (one-line help, the function adding its arguments), in the order --help lists them
COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None]]] = {
    "run": ("run a package executable like `ros2 run` (found through the ament index)", _add_run),
    "synth": ("generate synthetic scenes in the OPV2V on-disk format", _add_synth),
    "convert": ("convert an OPV2V / V2V4Real scenario folder to a rosbag2 MCAP bag", _add_convert),
    **MODEL_COMMANDS,
    "bench": (
        "per-frame latency of one CAV's forward pass by stage (benchmarks/bench_model.py)",
        _add_bench,
    ),
    "demo": ("run the main job on a bag over DDS and print the byte table", _add_demo),
    "link-study": (
        "the demo through the radio link over rates x losses x modes (root)",
        _add_link_study,
    ),
    "keys": ("demo CA and vehicle key pairs for signed CPMs (docs/security.md)", add_keys),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The `gevbev` parser. Only `command`'s arguments are added (all when None): they may
    import torch or numpy for their defaults and choices, which `gevbev --help` does not need
    (it stays well under 1 s)."""
    parser = argparse.ArgumentParser(
        prog="gevbev",
        description="GevBEV cooperative perception: evidential BEV maps over ROS 2.",
    )
    sub = parser.add_subparsers(title="commands", metavar="COMMAND", required=True)
    for name, (help_line, add_arguments) in COMMANDS.items():
        p = sub.add_parser(name, help=help_line)
        if command is None or command == name:
            add_arguments(p)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    import os

    # before torch loads OpenMP: busy-waiting threads are many times slower on shared cores
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in argv if not a.startswith("-")), "")  # the first positional
    if command == "bench":  # its arguments are bench_model's (--runs N, --json F, ...)
        return _bench(argv[argv.index(command) + 1 :])
    args = build_parser(command).parse_args(argv)
    handler: Handler = args.handler
    return handler(args)


if __name__ == "__main__":
    sys.exit(main())
