"""Latency of the GevBEV backbone (voxelize + encoder + decoder + compression) on CPU.

Its 'decoder' stage holds P0 for every point up to 7690a67 (docs/benchmarks/bench_backbone.md
is older); since then an eval-mode forward computes P0 only for stage two's keypoints."""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch
from numpy.typing import NDArray

from gevbev_core.model.config import BackboneConfig
from gevbev_core.model.sparse.backbone import Backbone
from gevbev_core.model.sparse.voxelize import PointBatch


def ring_cloud(
    beams: int = 64, azimuths: int = 1800, seed: int = 0
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """A 64-beam-like sweep: ground plane, walls at +-45 m and a few car boxes (sensor frame).

    Returns xyz float32[N, 3] and intensity float32[N]; N ~ 110k for 64 x 1800 rays.
    """
    rng = np.random.default_rng(seed)
    height = 1.9  # ground at z = -1.9 m, mid-voxel (a border would split it in two layers)
    elev = np.deg2rad(np.linspace(-24.9, 2.0, beams))
    azim = np.linspace(-np.pi, np.pi, azimuths, endpoint=False)
    el, az = np.meshgrid(elev, azim, indexing="ij")
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    dirs = dirs.reshape(-1, 3)
    t = np.full(len(dirs), np.inf)
    down = dirs[:, 2] < 0
    t[down] = -height / dirs[down, 2]
    # walls: the planes |x| = 45 and |y| = 45
    for axis in (0, 1):
        with np.errstate(divide="ignore"):
            tw = 45.0 / np.abs(dirs[:, axis])
        t = np.minimum(t, tw)
    boxes = rng.uniform([-35, -35], [35, 35], size=(12, 2))
    for cx, cy in boxes:
        lo = np.array([cx - 2.2, cy - 1.0, -height])
        hi = np.array([cx + 2.2, cy + 1.0, -height + 1.6])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (lo - 0.0) / dirs
            t2 = (hi - 0.0) / dirs
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (tmax >= tmin) & (tmin > 0)
        t = np.where(hit, np.minimum(t, tmin), t)
    ok = np.isfinite(t)
    xyz = dirs[ok] * t[ok, None] + rng.normal(0.0, 0.02, size=(int(ok.sum()), 3))
    inten = rng.uniform(0.0, 1.0, size=len(xyz))
    keep = (np.abs(xyz[:, 0]) < 50) & (np.abs(xyz[:, 1]) < 50)
    return xyz[keep].astype(np.float32), inten[keep].astype(np.float32)


STAGES = ("voxelize", "encoder", "decoder", "compress", "total")


def run_once(model: Backbone, points: PointBatch) -> tuple[list[float], list[int], list[int]]:
    """Stage latencies in ms, active sites per encoder stride and BEV cells (P2, P4)."""
    t0 = time.perf_counter()
    _, x0, _ = model.voxelize(points)
    t1 = time.perf_counter()
    enc = model.unet.encode(x0)
    t2 = time.perf_counter()
    unet = model.unet.decode(enc)
    t3 = time.perf_counter()
    p2, p4 = model.compress(unet)
    t4 = time.perf_counter()
    times = [(b - a) * 1e3 for a, b in ((t0, t1), (t1, t2), (t2, t3), (t3, t4), (t0, t4))]
    return times, [e.num_sites for e in enc], [p2.num_cells, p4.num_cells]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--runs", type=int, default=15)
    parser.add_argument("--warmup", type=int, default=4)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--beams", type=int, default=64)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    xyz, inten = ring_cloud(beams=args.beams)
    points = PointBatch.from_clouds([(xyz, inten)])
    models = {
        "paper": Backbone(BackboneConfig.paper()).eval(),
        "fast": Backbone(BackboneConfig.fast()).eval(),
    }
    times: dict[str, list[list[float]]] = {name: [] for name in models}
    sizes: dict[str, tuple[list[int], list[int]]] = {}
    # With other jobs on the cores, OpenMP's default spin-waiting makes 2 threads several
    # times slower than 1; OMP_WAIT_POLICY=PASSIVE avoids that.
    print(
        f"torch {torch.__version__}, {args.threads} threads, {points.xyz.shape[0]} points "
        f"({args.beams} beams), OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}; "
        f"CPU shared with other jobs: read medians"
    )
    with torch.inference_mode():
        # Warm-up: this VM backs fresh memory lazily, so the first runs are up to 20x slower.
        for _ in range(args.warmup):
            for model in models.values():
                run_once(model, points)
        for _ in range(args.runs):  # interleaved, so load spikes hit both alike
            for name, model in models.items():
                t, enc, bev = run_once(model, points)
                times[name].append(t)
                sizes[name] = (enc, bev)
    for name, runs in times.items():
        enc, bev = sizes[name]
        print(f"{name}: sites per stride 1/2/4/8 = {enc}, BEV cells P2 {bev[0]} P4 {bev[1]}")
        arr = np.asarray(runs)
        for i, stage in enumerate(STAGES):
            med, p90 = np.median(arr[:, i]), np.percentile(arr[:, i], 90)
            print(f"  {stage:9s} median {med:7.1f} ms  p90 {p90:7.1f} ms")
        print(f"  total mean {statistics.fmean(arr[:, -1]):.1f} ms over {args.runs} runs")


if __name__ == "__main__":
    main()
