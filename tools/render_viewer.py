"""Render one fused frame of the demo from the viewer topics to a PNG (the README's picture).

Usage: .venv/bin/python tools/render_viewer.py [--frame K] [--out docs/images/viewer_frame.png]
           [--bag bags/sample] [--checkpoint CKPT]

Runs the demo (`gevbev demo`: lock-step replay, the shipped weights, signed CPMs) with this
script as one more process on its DDS domain (--capture): it subscribes to the ego's viewer
topics, the ground-truth markers, the ego's cloud and the bag's TF tree, and writes frame K
(0-based, of the bag's frames) once its messages are in (gevbev_ros/viewer_frame.py). Then the
demo's table is printed as usual; the exit code is 1 if the frame never came.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def capture(ego: str, stamp_ns: int, out: Path, title: str) -> int:
    from gevbev_ros.spin import run_node
    from gevbev_ros.viewer_frame import ViewerCapture, ViewerFrame, render_png

    def wrote(frame: ViewerFrame) -> None:
        render_png(frame, out, title)
        print(f"render_viewer: wrote {out} (frame stamped {stamp_ns})", flush=True)

    return run_node("render_viewer", lambda node: ViewerCapture(node, ego, stamp_ns, wrote), [])


def main(argv: list[str] | None = None) -> int:
    sys.path.insert(0, str(REPO))
    from gevbev_ros.demo import SAMPLE_BAG

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frame", type=int, default=4, help="frame of the bag, 0-based (default 4)")
    p.add_argument("--out", type=Path, default=REPO / "docs" / "images" / "viewer_frame.png")
    p.add_argument("--bag", type=Path, default=SAMPLE_BAG)
    p.add_argument("--checkpoint", type=Path, default=None)
    p.add_argument(
        "--capture", nargs=3, metavar=("EGO", "STAMP_NS", "TITLE"), help=argparse.SUPPRESS
    )
    args = p.parse_args(argv)
    if args.capture:
        ego, stamp, title = args.capture
        return capture(ego, int(stamp), args.out, title)

    from rosbags.rosbag2 import Reader

    from gevbev_ros.demo import DemoConfig, DemoError, bag_cavs, print_table, run_demo

    if not (args.bag / "metadata.yaml").is_file():
        print(f"render_viewer: {args.bag}: no rosbag2 directory", file=sys.stderr)
        return 1
    ego = bag_cavs(args.bag)[0]
    with Reader(args.bag) as reader:
        cloud = [c for c in reader.connections if c.topic == f"/cav_{ego}/lidar/points"]
        stamps = [t for _, t, _ in reader.messages(connections=cloud)]
    if not 0 <= args.frame < len(stamps):
        print(f"render_viewer: --frame must be in 0..{len(stamps) - 1}", file=sys.stderr)
        return 1
    out = args.out.resolve()
    out.unlink(missing_ok=True)
    title = (
        f"{args.bag.name}, frame {args.frame} of {len(stamps)}, ego cav_{ego} (gevbev demo): the "
        "fused road confidence (CPM_all) and fused boxes\nof /ego/viewer/*, the ground-truth "
        "markers moved into the ego's LiDAR frame by the bag's TF"
    )
    me = str(Path(__file__).resolve())
    companion = (me, "--capture", ego, str(stamps[args.frame]), title, "--out", str(out))
    config = DemoConfig(
        bag=args.bag, checkpoint=args.checkpoint, companions=(("render_viewer", companion),)
    )
    try:
        result = run_demo(config)
    except DemoError as exc:
        print(f"render_viewer: the demo failed: {exc}", file=sys.stderr)
        return 1
    print_table(result)
    if not out.is_file():
        print(
            f"render_viewer: frame {args.frame} never came on the viewer topics", file=sys.stderr
        )
        return 1
    print(f"render_viewer: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
