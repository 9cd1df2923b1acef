"""Continuous-space training targets of the distribution heads: road and object layers."""

# Both layers draw targets the same way (paper, Distribution Head, last paragraph): seeds = the
# xy of every real LiDAR point (free-space points excluded), each seed plus n_tgt Gaussian
# offsets (sigma 3 m) marks cells of a voxel-sized (0.4 m) grid, and every marked cell yields
# ONE target, placed uniformly at random inside that cell: continuous positions, no two
# targets in one cell. (The public code jitters cell corners by N(0, 1 m) instead, which lets
# the targets drift up to metres out of the seeded region and piles them unevenly;
# jitter_sigma=1.0 reproduces it.)
#
# Road: label = the road raster's value at the target (its 0.2 m cell; outside the raster or
# in a cell made unknown by augmentation -> dropped); then at most 3000 positives and 3000
# negatives, drawn at random.
#
# Objects, the exact rule (paper, Implementation Details, and the public code): n_tgt = 1;
# label 1 inside the BEV footprint of a trainable GT box (more than MIN_BOX_POINTS points);
# 0 elsewhere. ALL targets within `margin` = 4 m of a trainable box's footprint are kept
# (positives and the negatives around them: "all the generated target points with a minimum
# distance of less than 4 m to any ground truth boxes' edges are kept"), and of the others
# background_per_box * n_gt random ones. Targets are added uniformly inside each box grown by
# 4 m (box_density per m2) so that box interiors and edges are densely covered. method.md's
# "ignored inside a 4x enlarged box" misreads the public code, which labels that band -1 only
# to exempt it from downsampling and then trains it as background; near_label=-1 gives the
# ignoring variant. Boxes with <= MIN_BOX_POINTS points are neither foreground nor
# background: targets inside them get -1 (ignored) — the public code drops such boxes and so
# trains their inside as background.
#
# Observability: "only targets in observed areas are used". The centre points the model
# predicts are known only after its forward pass, so the functions take them optionally
# (centres_xy): when given, targets without a centre strictly within nu (2 m) are dropped
# BEFORE the caps are applied, so the caps hold for what is trained; when not, the caller
# masks with observed() (the counts then drop below the caps).

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from gevbev_core.data.sample import MIN_BOX_POINTS, Sample, bev_box_query
from gevbev_core.data.types import F32, F64, BevRaster, GridSpec
from gevbev_core.errors import ConfigError

__all__ = [
    "IGNORE",
    "ObjectTargetConfig",
    "RoadTargetConfig",
    "Targets",
    "continuous_samples",
    "object_targets",
    "observed",
    "raster_lookup",
    "road_targets",
]

#: Label of targets the loss ignores.
IGNORE = -1
Fl = NDArray[np.floating]
Ip = NDArray[np.intp]


@dataclass(frozen=True)
class Targets:
    """Training targets of one layer in `frame_id`: xy float32[M, 2] (m), labels int8[M]
    (1 foreground, 0 background, -1 ignored)."""

    xy: F32
    labels: NDArray[np.int8]
    frame_id: str

    def __post_init__(self) -> None:
        if self.xy.ndim != 2 or self.xy.shape[1] != 2 or self.xy.dtype != np.float32:
            raise ValueError(
                f"Targets.xy must be float32[M, 2], got {self.xy.dtype}{self.xy.shape}"
            )
        if self.labels.shape != (len(self.xy),) or self.labels.dtype != np.int8:
            raise ValueError("Targets.labels must be int8[M] like xy")

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    def select(self, mask: NDArray[np.bool_] | Ip) -> Targets:
        return Targets(self.xy[mask], self.labels[mask], self.frame_id)

    @property
    def num_positive(self) -> int:
        return int(np.count_nonzero(self.labels == 1))

    @property
    def num_negative(self) -> int:
        return int(np.count_nonzero(self.labels == 0))

    @property
    def num_ignored(self) -> int:
        return int(np.count_nonzero(self.labels == IGNORE))


def _check_common(
    name: str, offsets: int, sigma: float, voxel: float, jitter: float | None
) -> None:
    if offsets < 0 or sigma < 0 or voxel <= 0 or (jitter is not None and jitter < 0):
        raise ConfigError(
            f"{name}: need offsets_per_point >= 0, offset_sigma >= 0, voxel > 0, "
            f"jitter_sigma None or >= 0; got {offsets}, {sigma}, {voxel}, {jitter}"
        )


@dataclass(frozen=True)
class RoadTargetConfig:
    """Road targets (paper defaults): offsets_per_point = n_tgt, offset_sigma (m), voxel (m)
    of the de-duplication grid, jitter_sigma (m; None: uniform inside the cell), caps."""

    offsets_per_point: int = 10
    offset_sigma: float = 3.0
    include_seeds: bool = True
    voxel: float = 0.4
    jitter_sigma: float | None = None
    max_positive: int = 3000
    max_negative: int = 3000

    def __post_init__(self) -> None:
        _check_common(
            "RoadTargetConfig",
            self.offsets_per_point,
            self.offset_sigma,
            self.voxel,
            self.jitter_sigma,
        )
        if self.max_positive < 0 or self.max_negative < 0:
            raise ConfigError("RoadTargetConfig: caps must be >= 0")


@dataclass(frozen=True)
class ObjectTargetConfig:
    """Object targets (paper defaults): as RoadTargetConfig for the seeds, plus margin (m)
    around the boxes within which every target is kept, box_density (targets per m2 added
    uniformly in each box grown by margin), background_per_box (far negatives per trainable
    box), min_points (boxes with <= this many points are ignored areas), near_label (label of
    targets within margin but outside boxes: 0 paper / public code, -1 ignored)."""

    offsets_per_point: int = 1
    offset_sigma: float = 3.0
    include_seeds: bool = True
    voxel: float = 0.4
    jitter_sigma: float | None = None
    margin: float = 4.0
    box_density: float = 2.0
    background_per_box: int = 50
    min_points: int = MIN_BOX_POINTS
    near_label: int = 0

    def __post_init__(self) -> None:
        _check_common(
            "ObjectTargetConfig",
            self.offsets_per_point,
            self.offset_sigma,
            self.voxel,
            self.jitter_sigma,
        )
        if self.margin < 0 or self.box_density < 0 or self.background_per_box < 0:
            raise ConfigError("ObjectTargetConfig: margin, box_density, background_per_box >= 0")
        if self.near_label not in (0, IGNORE):
            raise ConfigError(
                f"ObjectTargetConfig.near_label must be 0 or -1, got {self.near_label}"
            )


# ------------------------------------------------------------------------------- building blocks


def continuous_samples(
    seeds_xy: Fl,
    grid: GridSpec,
    rng: np.random.Generator,
    *,
    offsets: int,
    sigma: float,
    include_seeds: bool = True,
    jitter_sigma: float | None = None,
) -> F64:
    """Continuous BEV samples float64[K, 2]: one per cell of `grid` hit by a seed (if
    include_seeds) or by one of `offsets` N(0, sigma) offsets of each seed; placed uniformly
    in its cell (jitter_sigma None) or at the cell centre + N(0, jitter_sigma). Ordered by
    cell. seeds_xy float[N, 2]; hits outside the grid are dropped."""
    seeds = np.asarray(seeds_xy, np.float32).reshape(-1, 2)
    occ = np.zeros(grid.num_cells, bool)
    ox, oy, res = np.float32(grid.origin_x), np.float32(grid.origin_y), np.float32(grid.resolution)

    def mark(xy: F32) -> None:
        c = np.floor((xy[:, 0] - ox) / res)
        r = np.floor((xy[:, 1] - oy) / res)
        ok = (c >= 0) & (c < grid.width) & (r >= 0) & (r < grid.height)
        occ[r[ok].astype(np.int64) * grid.width + c[ok].astype(np.int64)] = True

    if include_seeds:
        mark(seeds)
    for _ in range(offsets):  # one seed-sized batch at a time bounds the memory
        mark(seeds + rng.standard_normal(seeds.shape, np.float32) * np.float32(sigma))
    cells = np.flatnonzero(occ)
    r, c = np.divmod(cells, grid.width)
    xy = np.stack(
        [grid.origin_x + (c + 0.5) * grid.resolution, grid.origin_y + (r + 0.5) * grid.resolution],
        axis=1,
    )
    if jitter_sigma is None:
        xy += rng.uniform(-0.5, 0.5, xy.shape) * grid.resolution
    else:
        xy += rng.normal(0.0, 1.0, xy.shape) * jitter_sigma
    return xy


def raster_lookup(
    raster: BevRaster, xy: Fl, valid: NDArray[np.bool_] | None = None
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Value bool[M] of the raster cell holding each point xy float[M, 2] (the nearest cell
    centre) and known bool[M]: the point is inside the raster and its cell valid."""
    cell, inside = raster.grid.cell_of(np.asarray(xy, np.float64).reshape(-1, 2))
    value = np.zeros(len(cell), bool)
    value[inside] = raster.mask.ravel()[cell[inside]]
    known = inside.copy()
    if valid is not None:
        known[inside] = valid.ravel()[cell[inside]]
    return value, known


def observed(xy: Fl, centres_xy: Fl, nu: float = 2.0) -> NDArray[np.bool_]:
    """Bool[M]: some centre of centres_xy float[C, 2] lies strictly within nu (m) of xy[M, 2]."""
    q = np.asarray(xy, np.float64).reshape(-1, 2)
    c = np.asarray(centres_xy, np.float64).reshape(-1, 2)
    if len(q) == 0 or len(c) == 0:
        return np.zeros(len(q), bool)
    d, _ = cKDTree(c).query(q, k=1, distance_upper_bound=nu)
    return np.asarray(d < nu, np.bool_)


def _subset(idx: Ip, k: int, rng: np.random.Generator) -> Ip:
    """At most k of idx, a uniform random subset (sorted)."""
    if len(idx) <= k:
        return idx
    return np.sort(rng.choice(idx, size=k, replace=False))


def _dedup_grid(x: tuple[float, float], y: tuple[float, float], voxel: float) -> GridSpec:
    w = int(np.ceil((x[1] - x[0]) / voxel - 1e-9))
    h = int(np.ceil((y[1] - y[0]) / voxel - 1e-9))
    return GridSpec(voxel, w, h, x[0], y[0])


def _seeds(sample: Sample) -> F32:
    return np.ascontiguousarray(sample.points[~sample.is_free_space, :2])


# ------------------------------------------------------------------------------------ layers


def road_targets(
    sample: Sample,
    rng: np.random.Generator,
    cfg: RoadTargetConfig = RoadTargetConfig(),
    *,
    centres_xy: Fl | None = None,
    nu: float = 2.0,
) -> Targets:
    """Road-layer targets of a sample (labels 1 road, 0 not road; see the module notes).

    Raises ConfigError when the sample has no road raster (V2V4Real has no road GT).
    """
    road = sample.road
    if road is None:
        raise ConfigError(
            f"road_targets: sample {sample.scenario}/{sample.frame_index} has no road raster; "
            "train the road head only on data with road ground truth (OPV2V _bev.png)"
        )
    g = road.grid
    grid = _dedup_grid(
        (g.origin_x, g.origin_x + g.width * g.resolution),
        (g.origin_y, g.origin_y + g.height * g.resolution),
        cfg.voxel,
    )
    xy = continuous_samples(
        _seeds(sample),
        grid,
        rng,
        offsets=cfg.offsets_per_point,
        sigma=cfg.offset_sigma,
        include_seeds=cfg.include_seeds,
        jitter_sigma=cfg.jitter_sigma,
    )
    value, known = raster_lookup(road, xy, sample.road_valid)
    if centres_xy is not None:
        known &= observed(xy, centres_xy, nu)
    xy, value = xy[known], value[known]
    keep = np.sort(
        np.concatenate(
            [
                _subset(np.flatnonzero(value), cfg.max_positive, rng),
                _subset(np.flatnonzero(~value), cfg.max_negative, rng),
            ]
        )
    )
    return Targets(xy[keep].astype(np.float32), value[keep].astype(np.int8), sample.frame_id)


def _box_samples(boxes: F64, margin: float, density: float, rng: np.random.Generator) -> F64:
    """Float64[S, 2]: uniform samples in each box footprint grown by margin on every side."""
    if len(boxes) == 0 or density == 0:
        return np.zeros((0, 2))
    ext = boxes[:, 3:5] + 2 * margin
    counts = np.ceil(ext[:, 0] * ext[:, 1] * density).astype(np.int64)
    b = np.repeat(np.arange(len(boxes)), counts)
    uv = (rng.random((len(b), 2)) - 0.5) * ext[b]
    c, s = np.cos(boxes[b, 6]), np.sin(boxes[b, 6])
    return np.stack(
        [boxes[b, 0] + c * uv[:, 0] - s * uv[:, 1], boxes[b, 1] + s * uv[:, 0] + c * uv[:, 1]],
        axis=1,
    )


def object_targets(
    sample: Sample,
    rng: np.random.Generator,
    cfg: ObjectTargetConfig = ObjectTargetConfig(),
    *,
    centres_xy: Fl | None = None,
    nu: float = 2.0,
) -> Targets:
    """Object-layer targets of a sample (labels 1 in a box, 0 background, -1 ignored; the
    exact rule is in the module notes). Targets outside sample.crop's x, y range are dropped."""
    trainable = sample.trainable_boxes(cfg.min_points)
    gt = sample.boxes.data[trainable]
    ignored_boxes = sample.boxes.data[~trainable]
    crop = sample.crop
    grid = _dedup_grid(crop.x, crop.y, cfg.voxel)
    seeded = continuous_samples(
        _seeds(sample),
        grid,
        rng,
        offsets=cfg.offsets_per_point,
        sigma=cfg.offset_sigma,
        include_seeds=cfg.include_seeds,
        jitter_sigma=cfg.jitter_sigma,
    )
    extra = _box_samples(gt, cfg.margin, cfg.box_density, rng)
    xy = np.concatenate([seeded, extra])
    from_box = np.arange(len(xy)) >= len(seeded)
    ok = crop.contains_xy(xy)
    xy, from_box = xy[ok], from_box[ok]

    in_box, dist = bev_box_query(xy, gt, cfg.margin)
    in_ignored, _ = bev_box_query(xy, ignored_boxes, 0.0)
    near = dist < cfg.margin
    labels = np.zeros(len(xy), np.int8)
    labels[near] = cfg.near_label
    labels[in_ignored >= 0] = IGNORE
    labels[in_box >= 0] = 1
    far = ~near & (in_ignored < 0)
    keep = ~(far & from_box)  # the corners of the grown rectangles lie beyond the margin
    if centres_xy is not None:
        keep &= observed(xy, centres_xy, nu)
    background = _subset(np.flatnonzero(keep & far), cfg.background_per_box * len(gt), rng)
    chosen = np.sort(np.concatenate([np.flatnonzero(keep & ~far), background]))
    return Targets(xy[chosen].astype(np.float32), labels[chosen], sample.frame_id)
