"""Synthetic-world speed: one frame of K CAVs (ray casting + points + rasters), and I/O.

Run: .venv/bin/python benchmarks/bench_synth.py [--repeats 10] [--cavs 3] [--beams 64] [--seed 0]
Prints median and p90 wall time over the scenario's frames (the ASCII PCD writing is timed
separately: it is slow by format, not by the simulation). Writes nothing into docs/.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from gevbev_core.data.opv2v import write_cav_frame
from gevbev_core.data.synth import make_scenario, render_frame


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=10, help="frames rendered (and timed)")
    ap.add_argument("--cavs", type=int, default=3)
    ap.add_argument("--beams", type=int, default=64, choices=(32, 64))
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    t0 = time.perf_counter()
    sc = make_scenario(a.seed, frames=a.repeats, cavs=a.cavs, beams=a.beams)
    t_setup = time.perf_counter() - t0
    render_frame(sc, 0)  # warm caches (ray directions)
    times, points, objects = [], [], []
    frames = []
    for k in range(a.repeats):
        t = time.perf_counter()
        f = render_frame(sc, k)
        times.append(time.perf_counter() - t)
        points += [len(c.points) for c in f]
        objects += [len(c.objects) for c in f]
        frames.append(f)
    io: dict[str, list[float]] = {"pcd": [], "bin": []}
    with tempfile.TemporaryDirectory() as tmp:
        for fmt in ("pcd", "bin"):
            for f in frames[:3]:
                t = time.perf_counter()
                for c in f:
                    write_cav_frame(Path(tmp) / fmt, c, points_format=fmt)
                io[fmt].append(time.perf_counter() - t)
    ms = np.array(times) * 1e3
    print(f"scenario setup (town + traffic, {a.repeats} frames): {t_setup:.2f} s")
    print(
        f"render_frame, {a.cavs} CAVs x {a.beams} beams x 1800 columns:"
        f" median {np.median(ms):.0f} ms, p90 {np.percentile(ms, 90):.0f} ms"
        f" over {a.repeats} frames"
    )
    print(
        f"points per CAV: median {np.median(points):.0f} (min {min(points)}, max {max(points)});"
        f" objects per CAV: median {np.median(objects):.0f}"
    )
    for fmt, v in io.items():
        print(f"write_cav_frame x {a.cavs} ({fmt}): median {np.median(v) * 1e3:.0f} ms per frame")


if __name__ == "__main__":
    main()
