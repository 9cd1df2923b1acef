"""CPM sizes, encode/decode time and the IoU cost of COMPACT quantisation on synthetic frames.

Run: .venv/bin/python benchmarks/bench_cpm.py [--repeats 50] [--seed 0]
One frame = an ego and 4 cooperative CAVs on a 250 x 250 grid of 0.4 m, two layers. The
evidence is synthetic but shaped like GevBEV output: spatially smooth, falling off with range,
exactly zero for the weaker class in places (ReLU heads), observed areas with holes.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import convolve, gaussian_filter

from gevbev_core.cpm.encoding import (
    MaskEncoding,
    compact_roundtrip,
    decode_compact,
    decode_float32,
    encode_compact,
    encode_float32,
    encode_request_mask,
    paper_bytes,
)
from gevbev_core.cpm.select import make_request
from gevbev_core.data.types import GridSpec

GRID = GridSpec.centered(50.0, 0.4)
N = GRID.num_cells
NU, SIGMA = 2.0, 0.6  # m: evidence range and Gaussian spread
F = NDArray[np.float64]
Msg = tuple[NDArray[np.bool_], NDArray[np.uint32], NDArray[np.float32]]


def smooth(rng: np.random.Generator, sigma: float) -> F:
    x = gaussian_filter(rng.standard_normal((GRID.height, GRID.width)), sigma)
    return (x / x.std()).ravel()


@dataclass
class Cav:
    evidence: NDArray[np.float32]  # [N, 2] at the ego grid's cells, 0 where unobserved
    observed: NDArray[np.bool_]  # [N]


def make_cav(rng: np.random.Generator, latent: F, xy: tuple[float, float], radius: float) -> Cav:
    """GevBEV-like evidence: centre points on 0.4 m cells, sparser with range (LiDAR rings),
    ReLU evidence per centre from a noisy logit, spread by a Gaussian (sigma 0.6 m) over
    nu = 2 m. With the centres on the grid this is a truncated convolution; observed = a
    centre strictly within nu."""
    centres = GRID.cell_centers()
    d = np.hypot(centres[:, 0] - xy[0], centres[:, 1] - xy[1])
    visible = (d < radius) & (smooth(rng, 6) > -1.0)  # occlusion holes
    is_centre = visible & (rng.random(N) < np.minimum(1.0, 8.0 / np.maximum(d, 1e-3)))
    logit = 3.0 * latent + 0.5 * smooth(rng, 3) + rng.normal(0, 1.5, N)
    o = np.stack([np.maximum(logit, 0), np.maximum(-logit, 0)], 1) * is_centre[:, None]
    r = int(NU / GRID.resolution)
    off = np.arange(-r, r + 1) * GRID.resolution
    d2 = off[:, None] ** 2 + off[None, :] ** 2
    inside = d2 < NU**2
    kernel = np.where(inside, np.exp(-0.5 * d2 / SIGMA**2), 0.0)
    hw = (GRID.height, GRID.width)
    ev = np.stack(
        [convolve(o[:, k].reshape(hw), kernel, mode="constant").ravel() for k in (0, 1)], 1
    )
    observed = convolve(is_centre.reshape(hw).astype(float), inside.astype(float), mode="constant")
    return Cav(ev.astype(np.float32), observed.ravel() > 0.5)


def make_frame(rng: np.random.Generator, layer: str) -> tuple[NDArray[np.bool_], Cav, list[Cav]]:
    """(ground truth bool[N], ego, 4 coops) of one layer."""
    latent = smooth(rng, 5 if layer == "road" else 2.5)
    gt = latent > (0.0 if layer == "road" else 1.0)
    latent = np.where(gt, 1.0, -1.0) + 0.3 * latent
    ego = make_cav(rng, latent, (0.0, 0.0), 30.0)
    coops = [
        make_cav(rng, latent, tuple(rng.uniform(-30, 30, 2)), float(rng.uniform(22, 25)))
        for _ in range(4)
    ]
    return gt, ego, coops


def uncertainty(ev: NDArray[np.float32], observed: NDArray[np.bool_]) -> NDArray[np.float32]:
    u = 2.0 / (2.0 + ev.astype(np.float64).sum(1))
    return np.where(observed, u, 1.0).astype(np.float32)


def answer(
    request: NDArray[np.bool_], coop: Cav
) -> tuple[NDArray[np.uint32], NDArray[np.float32]]:
    cells = np.flatnonzero(request & coop.observed & (coop.evidence.sum(1) > 0))
    return cells.astype(np.uint32), coop.evidence[cells]


def iou(pred: NDArray[np.bool_], gt: NDArray[np.bool_]) -> float:
    union = int((pred | gt).sum())
    return float((pred & gt).sum()) / union if union else 1.0


def timed(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        fn()
        ts.append((time.perf_counter_ns() - t0) / 1e6)
    return float(np.median(ts)), float(np.percentile(ts, 90))


def frame_time(msgs: list[Msg], repeats: int, **kw: Any) -> tuple[float, float]:
    """(median, p90) ms to encode and decode all of one frame's messages with COMPACT(**kw)."""

    def run() -> None:
        for r, c, e in msgs:
            decode_compact(encode_compact(r, c, e, **kw), r)

    return timed(run, repeats)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--u-ego", type=float, default=0.5)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)

    msgs: list[Msg] = []
    share_all: list[Msg] = []
    print(f"frame: ego + 4 coops, {GRID.width} x {GRID.height} grid, u_ego = {args.u_ego}")
    print("layer   IoU exact  IoU 8-bit  IoU 16-bit  flipped (8-bit)  requested  answered")
    for layer in ("road", "object"):
        gt, ego, coops = make_frame(rng, layer)
        req = make_request(uncertainty(ego.evidence, ego.observed), None, args.u_ego)
        fused = {k: ego.evidence.astype(np.float64) for k in ("exact", "8", "16")}
        for coop in coops:
            cells, ev = answer(req, coop)
            msgs.append((req, cells, ev))
            share_all.append((np.ones(N, bool), *answer(np.ones(N, bool), coop)))
            fused["exact"][cells] += ev
            for bits in (8, 16):
                fused[str(bits)][cells] += compact_roundtrip(req, cells, ev, bits=bits)
        pred = {k: v[:, 0] > v[:, 1] for k, v in fused.items()}
        print(
            f"{layer:7s} {iou(pred['exact'], gt):9.4f}  {iou(pred['8'], gt):9.4f}  "
            f"{iou(pred['16'], gt):10.4f}  {int((pred['8'] != pred['exact']).sum()):15d}  "
            f"{int(req.sum()):9d}  {[int(m[1].size) for m in msgs[-4:]]}"
        )

    masks = [msgs[0][0], msgs[4][0]]
    packed = [len(encode_request_mask(m, MaskEncoding.PACKED)[1]) for m in masks]
    zipped = [len(encode_request_mask(m, MaskEncoding.ZLIB)[1]) for m in masks]
    print(f"\nrequest masks (road, object): MASK_PACKED {packed} B, MASK_ZLIB {zipped} B")
    for name, group in (("selective", msgs), ("share-all", share_all)):
        k = sum(int(m[1].size) for m in group)
        f32 = sum(len(encode_float32(c, e)) for _, c, e in group)
        cmp = sum(len(encode_compact(r, c, e)) for r, c, e in group)
        print(
            f"\n{name}: {k} answered cells in 8 responses; paper {paper_bytes(k)} B, "
            f"FLOAT32 {f32} B, COMPACT {cmp} B ({paper_bytes(k) / max(cmp, 1):.2f}x < paper)"
        )

    k_all = sum(int(m[1].size) for m in msgs)
    print(f"\nCOMPACT variants on the selective frame ({args.repeats // 5} repeats):")
    print("  bits delta compressor     bytes  paper/bytes  enc+dec ms median")
    for bits in (8, 16):
        for delta in (True, False, None):
            for comp in ("zlib", "lzma", "none"):
                kw: dict[str, Any] = {"bits": bits, "delta": delta, "compressor": comp}
                size = sum(len(encode_compact(r, c, e, **kw)) for r, c, e in msgs)
                med, _ = frame_time(msgs, max(3, args.repeats // 5), **kw)
                tag = "auto" if delta is None else str(int(delta))
                print(
                    f"  {bits:4d} {tag:5s} {comp:10s} {size:9d}  "
                    f"{paper_bytes(k_all) / size:11.2f}  {med:8.2f}"
                )

    print(f"\nencode + decode of one frame's 8 CPM layers, {args.repeats} repeats:")
    med, p90 = frame_time(msgs, args.repeats)
    print(f"  COMPACT (default)  median {med:6.2f} ms  p90 {p90:6.2f} ms")

    def float32_frame() -> None:
        for _, c, e in msgs:
            decode_float32(encode_float32(c, e), num_grid_cells=N)

    med, p90 = timed(float32_frame, args.repeats)
    print(f"  FLOAT32            median {med:6.2f} ms  p90 {p90:6.2f} ms")
    response_time(rng, msgs[0][0], max(3, args.repeats // 5))


def response_time(rng: np.random.Generator, mask: NDArray[np.bool_], repeats: int) -> None:
    """make_response of one coop (both layers) drawing a real EvidenceField."""
    from gevbev_core.cpm.select import CpmRequestData, Strategy, make_response
    from gevbev_core.evidential import EvidenceField

    centres = GRID.cell_centers()
    keep = np.hypot(centres[:, 0] - 20, centres[:, 1]) < 30.0  # a coop 20 m ahead
    keep &= rng.random(N) < 0.6
    xy = (centres[keep] - [20.0, 0.0]).astype(np.float32)  # in the coop's own frame
    m = len(xy)
    field = EvidenceField(
        xy,
        rng.uniform(0, 5, (m, 2)).astype(np.float32),
        rng.uniform(0.1, 1.0, (m, 4)).astype(np.float32),
        "coop/lidar",
    )
    req = CpmRequestData("ego", 0, 0, np.eye(4), GRID, 0.5, Strategy.ALL, mask, mask.copy())
    t_map_from_coop = np.eye(4)
    t_map_from_coop[0, 3] = 20.0
    resp = make_response(req, field, field, t_map_from_coop, sender_id="c", stamp_ns=0)
    med, p90 = timed(
        lambda: make_response(req, field, field, t_map_from_coop, sender_id="c", stamp_ns=0),
        repeats,
    )
    print(
        f"\nmake_response, EvidenceField of {m} centres, {int(mask.sum())} requested and "
        f"{len(resp.road)} answered cells per layer, 2 layers: "
        f"median {med:.1f} ms, p90 {p90:.1f} ms"
    )


if __name__ == "__main__":
    main()
