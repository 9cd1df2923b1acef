"""`gevbev`: one command line with subcommands (run, synth, convert, demo, ...)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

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


SUBCOMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [_add_run]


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
    args = build_parser().parse_args(argv)
    handler: Handler = args.handler
    return handler(args)


if __name__ == "__main__":
    sys.exit(main())
