"""Speed of `gevbev convert` (OPV2V scenario -> MCAP bag) on synthetic 64-beam scenes."""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
from pathlib import Path

from benchmarks.record import write_record


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--frames", type=int, default=6)
    p.add_argument("--cavs", type=int, default=3)
    p.add_argument("--beams", type=int, default=64, choices=(32, 64))
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--no-write", action="store_true", help="print only, leave docs/ alone")
    args = p.parse_args()

    from gevbev_core.data.synth import generate
    from gevbev_ros.convert import convert

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for points in ("pcd", "bin"):
            (scenario,) = generate(
                root / points,
                scenarios=1,
                frames=args.frames,
                cavs=args.cavs,
                seed=7,
                beams=args.beams,
                split="test",
                points_format=points,
                progress=False,
            )
            for compress in (True, False):
                rates = []
                for run in range(args.runs):
                    out = root / f"bag_{points}_{compress}_{run}"
                    report = convert(scenario, out, compress=compress, progress=False)
                    rates.append(report.frames * args.cavs / report.frame_seconds)
                    size = sum(f.stat().st_size for f in out.iterdir())
                    shutil.rmtree(out)
                row = {
                    "points file": points,
                    "zstd chunks": "yes" if compress else "no",
                    "CAV-frames/s (median)": f"{statistics.median(rates):.1f}",
                    "min..max": f"{min(rates):.1f}..{max(rates):.1f}",
                    "bag MB per CAV-frame": f"{size / 1e6 / (report.frames * args.cavs):.2f}",
                    "points per cloud": sum(report.points.values()) // (report.frames * args.cavs),
                }
                print(row, flush=True)
                rows.append(row)
    if not args.no_write:
        notes = (
            f"{args.frames} frames x {args.cavs} CAVs, {args.beams} beams, {args.runs} runs each; "
            "target >= 20 CAV-frames/s (frames per second per CAV stream). Includes reading the "
            "OPV2V files (PCD/bin, YAML, BEV PNG), building and serializing the messages and "
            "writing the MCAP; excludes the one-off start-up (imports, type store: ~0.5 s)."
        )
        print(write_record("bench_convert", "Converter speed", rows, notes))


if __name__ == "__main__":
    main()
