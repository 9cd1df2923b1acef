"""Point-cloud augmentation: free-space points along LiDAR rays and consistent geometric jitter."""

# Free space (paper, Data Augmentation / Implementation Details): a ground hit (z < h_fs in the
# sensor frame of the CAV that measured it) says the ray before it crossed empty space, so
# points are added on the ray toward that CAV's sensor at planar distances `distances()` before
# the hit, those still below h_fs kept, voxel-downsampled, intensity -1.
# Distances: the paper gives h_fs = -1.5 m, d_fs = 1.5 m, s_fs = 7.5 m for OPV2V (s_fs = 9 m
# for V2V4Real) and calls d_fs the limited distance and s_fs the step; read literally (a 7.5 m
# step inside 1.5 m) that samples nothing, so the two names are swapped there: a 1.5 m step up
# to 7.5 m, i.e. 1.5, 3, 4.5, 6, 7.5 m. The public code instead samples arange(1, d + step,
# step), which with (7.5, 1.5) gives the 1, 2.5, ..., 8.5 m of method.md: it starts at a
# hard-coded 1 m and overshoots the 7.5 m limit. We follow the paper's text (start = step,
# never beyond d_fs); start= reproduces the public code (start 1.0, distance 8.5).
# Distances are planar (as the public code: it scales xyz by (d - delta) / d with d the xy
# range), so each sample lies exactly on the 3D ray.
#
# Geometric (train only): p' = s * F * Rz(theta) * p + t, theta ~ U[-pi, pi), F = diag(+-1,
# +-1, 1) (each axis mirrored with probability 1/2), s ~ U(0.95, 1.05) and t ~ N(0, 0.2 m) per
# axis, applied to points, boxes, rasters and sensor origins alike. Two readings were settled
# against the public code: (1) the "N(0, 0.2) m noise added to all the points" is ONE offset
# [dx, dy, dz] per sample (a translation; per-point 0.2 m noise would blur 0.2 m voxels), so
# translation_sigma = 0.2 and the per-point point_noise_sigma defaults to 0; (2) the public
# code scales each axis independently, which turns a rotated box into a parallelogram; we draw
# one isotropic scale so boxes stay boxes.

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from gevbev_core.data.types import F32, F64, BevRaster, Boxes3D, wrap_angle
from gevbev_core.errors import ConfigError

if TYPE_CHECKING:
    from gevbev_core.data.sample import Sample

__all__ = [
    "FreeSpaceConfig",
    "GeometricConfig",
    "GeometricTransform",
    "add_free_space",
    "affine_points",
    "augment_geometric",
    "free_space_points",
    "voxel_downsample",
]

Fl = NDArray[np.floating]
# Largest dense voxel table voxel_downsample builds (entries); beyond it, it sorts instead.
_DENSE_MAX = 1 << 24


@dataclass(frozen=True)
class FreeSpaceConfig:
    """Free-space sampling: height h_fs (m, sensor frame), planar distances before the hit
    start, start + step, ... <= distance (m; start None = step), voxel size of the
    downsampling (m). Defaults: OPV2V (paper); V2V4Real: FreeSpaceConfig.v2v4real()."""

    height: float = -1.5
    step: float = 1.5
    distance: float = 7.5
    start: float | None = None
    voxel: float = 0.4

    def __post_init__(self) -> None:
        start = self.step if self.start is None else self.start
        if not (self.step > 0 and self.voxel > 0 and 0 < start <= self.distance):
            raise ConfigError(
                "FreeSpaceConfig: need step > 0, voxel > 0 and 0 < start <= distance, got "
                f"step={self.step}, voxel={self.voxel}, start={start}, distance={self.distance}"
            )

    @staticmethod
    def opv2v() -> FreeSpaceConfig:
        return FreeSpaceConfig()

    @staticmethod
    def v2v4real() -> FreeSpaceConfig:
        """The paper's V2V4Real setting: the longer x range gets samples up to 9 m."""
        return FreeSpaceConfig(distance=9.0)

    def distances(self) -> F64:
        """Float64[S]: planar distances (m) before each hit at which points are added."""
        start = self.step if self.start is None else self.start
        n = int(np.floor((self.distance - start) / self.step + 1e-9)) + 1
        return start + self.step * np.arange(n, dtype=np.float64)


def affine_points(m: F64, pts: Fl) -> NDArray[np.floating]:
    """Points float[N, D] (D = 2 or 3) mapped by the homogeneous matrix m float[D+1, D+1],
    dtype kept.

    Column arithmetic instead of `pts @ m.T`: an [N, 3] x [3, 3] BLAS call measured 40-70 ms
    for 110k points here (OpenBLAS threads on busy cores) against 0.3 ms for this.
    """
    d = pts.shape[1]
    out = np.empty(pts.shape, pts.dtype)
    for i in range(d):
        acc = pts[:, 0] * pts.dtype.type(m[i, 0])
        for j in range(1, d):
            acc += pts[:, j] * pts.dtype.type(m[i, j])
        out[:, i] = acc + pts.dtype.type(m[i, d])
    return out


def voxel_downsample(coords: Fl, size: float) -> NDArray[np.intp]:
    """Indices intp[K] of one point per occupied voxel of edge `size` (coords float[N, D]).

    Which member of a voxel survives is deterministic but unspecified; the result is ordered
    by voxel.
    """
    if len(coords) == 0:
        return np.zeros(0, np.intp)
    k = np.floor(np.asarray(coords, np.float64) / size).astype(np.int64)
    k -= k.min(axis=0)
    span = k.max(axis=0) + 1
    if float(np.prod(span.astype(np.float64))) <= _DENSE_MAX:
        lin = np.ravel_multi_index(tuple(k.T), tuple(int(s) for s in span))
        table = np.full(int(np.prod(span)), -1, np.intp)
        # With repeated voxels one of the writers wins; any member represents its voxel.
        table[lin] = np.arange(len(k), dtype=np.intp)
        return table[table >= 0]
    _, first = np.unique(k, axis=0, return_index=True)
    return np.asarray(first, np.intp)


def free_space_points(xyz: Fl, cfg: FreeSpaceConfig = FreeSpaceConfig()) -> F32:
    """Free-space points float32[F, 3] of one CAV's cloud xyz float[N, 3] in ITS sensor frame.

    For every hit with z < cfg.height: the points on the ray sensor -> hit whose planar range
    is cfg.distances() shorter than the hit's (those past the sensor dropped), kept where
    z < cfg.height, then one per cfg.voxel voxel.
    """
    p = np.asarray(xyz, np.float32).reshape(-1, 3)
    g = p[p[:, 2] < cfg.height]
    d = np.hypot(g[:, 0], g[:, 1])
    g, d = g[d > 0], d[d > 0]
    scale = 1.0 - cfg.distances().astype(np.float32)[None, :] / d[:, None]  # [G, S]
    z = g[:, None, 2] * scale
    keep = (scale > 0) & (z < cfg.height)
    gi, si = np.nonzero(keep)
    out = g[gi] * scale[gi, si, None]
    return np.ascontiguousarray(out[voxel_downsample(out, cfg.voxel)], np.float32)


def add_free_space(sample: Sample, cfg: FreeSpaceConfig = FreeSpaceConfig()) -> Sample:
    """The sample with free-space points of every CAV added (cav_index of the CAV, intensity
    -1), cropped to sample.crop.

    Works from the sample's (already cropped) points: hits outside the crop add nothing, so
    prefer build_sample(free_space=...), which samples before cropping.
    """
    if sample.is_free_space.any():
        raise ConfigError(
            f"add_free_space: {sample.scenario}/{sample.frame_index} already has free-space "
            "points (built with free_space=?); adding them twice duplicates them"
        )
    pts, idx = [sample.points], [sample.cav_index]
    for k in range(sample.num_cavs):
        t = sample.t_ego_from_cav[k]
        own = sample.points[(sample.cav_index == k) & ~sample.is_free_space]
        fs = free_space_points(affine_points(np.linalg.inv(t), own.astype(np.float64)), cfg)
        back = affine_points(t, fs.astype(np.float64))
        back = back[sample.crop.contains(back)]
        pts.append(back.astype(np.float32))
        idx.append(np.full(len(back), k, np.int64))
    n_new = sum(len(p) for p in pts[1:])
    return replace(
        sample,
        points=np.concatenate(pts),
        intensity=np.concatenate([sample.intensity, np.full(n_new, -1.0, np.float32)]),
        cav_index=np.concatenate(idx),
    )


# ------------------------------------------------------------------------------- geometric


@dataclass(frozen=True)
class GeometricConfig:
    """Random geometric augmentation (paper defaults). Rotation about z ~ U[-max_rotation,
    max_rotation) rad; flip_x / flip_y: mirror that axis with probability 1/2; isotropic scale
    ~ U(scale_range); translation ~ N(0, translation_sigma) m per axis (one per sample);
    point_noise_sigma: extra per-point N(0, sigma) m on the points only (0: off)."""

    max_rotation: float = float(np.pi)
    flip_x: bool = True
    flip_y: bool = True
    scale_range: tuple[float, float] = (0.95, 1.05)
    translation_sigma: float = 0.2
    point_noise_sigma: float = 0.0

    def __post_init__(self) -> None:
        lo, hi = self.scale_range
        if not (0 < lo <= hi and self.max_rotation >= 0):
            raise ConfigError(f"GeometricConfig: need 0 < scale lo <= hi, got {self.scale_range}")
        if self.translation_sigma < 0 or self.point_noise_sigma < 0:
            raise ConfigError("GeometricConfig: sigmas must be >= 0")


@dataclass(frozen=True)
class GeometricTransform:
    """p' = scale * F * Rz(rotation) * p + translation, F = diag(-1 if flip_x, -1 if flip_y, 1).

    translation float64[3] (m). An affine map (mirroring when exactly one flip is set).
    """

    rotation: float = 0.0
    flip_x: bool = False
    flip_y: bool = False
    scale: float = 1.0
    translation: F64 = field(default_factory=lambda: np.zeros(3))

    @staticmethod
    def sample(
        rng: np.random.Generator, cfg: GeometricConfig = GeometricConfig()
    ) -> GeometricTransform:
        """A random transform; draws the same number of values whatever cfg says."""
        rot = float(rng.uniform(-cfg.max_rotation, cfg.max_rotation))
        fx, fy = rng.random(2) < 0.5
        s = float(rng.uniform(*cfg.scale_range))
        t = rng.normal(0.0, 1.0, 3) * cfg.translation_sigma
        return GeometricTransform(rot, bool(fx and cfg.flip_x), bool(fy and cfg.flip_y), s, t)

    @property
    def linear(self) -> F64:
        """Float64[3, 3]: the linear part scale * F * Rz."""
        c, s = np.cos(self.rotation), np.sin(self.rotation)
        f = np.diag([-1.0 if self.flip_x else 1.0, -1.0 if self.flip_y else 1.0, 1.0])
        return np.asarray(self.scale * f @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]))

    @property
    def matrix(self) -> F64:
        """Float64[4, 4] homogeneous form."""
        m = np.eye(4)
        m[:3, :3] = self.linear
        m[:3, 3] = self.translation
        return m

    def apply_points(self, xyz: Fl) -> NDArray[np.floating]:
        """Points float[N, 3] moved (dtype kept)."""
        return affine_points(self.matrix, xyz)

    def apply_xy(self, xy: Fl) -> NDArray[np.floating]:
        """BEV points float[N, 2] moved (dtype kept)."""
        m = np.eye(3)
        m[:2, :2] = self.linear[:2, :2]
        m[:2, 2] = self.translation[:2]
        return affine_points(m, xy)

    def apply_yaw(self, yaw: Fl) -> F64:
        """Headings float[N] (rad) moved: the direction (cos, sin) mapped by F * Rz."""
        lin = self.linear[:2, :2]
        c, s = np.cos(yaw), np.sin(yaw)
        return wrap_angle(np.arctan2(lin[1, 0] * c + lin[1, 1] * s, lin[0, 0] * c + lin[0, 1] * s))

    def apply_boxes(self, boxes: Boxes3D) -> Boxes3D:
        """Boxes moved: centres mapped, sizes scaled, headings mapped (mirrors handled)."""
        d = boxes.data.copy()
        d[:, :3] = self.apply_points(d[:, :3])
        d[:, 3:6] *= self.scale
        d[:, 6] = self.apply_yaw(d[:, 6])
        return Boxes3D(d, boxes.frame_id, boxes.ids.copy(), boxes.labels.copy())

    def apply_raster(
        self, raster: BevRaster, valid: NDArray[np.bool_] | None = None
    ) -> tuple[BevRaster, NDArray[np.bool_]]:
        """The raster moved onto its own grid: each cell takes the value of the source cell
        holding the inverse image of its centre (nearest neighbour). Also returns valid
        bool[H, W]: the source lies inside the raster (and was valid itself)."""
        g = raster.grid
        inv = np.linalg.inv(self.linear[:2, :2])
        qx = g.origin_x + (np.arange(g.width) + 0.5) * g.resolution - self.translation[0]
        qy = g.origin_y + (np.arange(g.height) + 0.5) * g.resolution - self.translation[1]
        px = inv[0, 0] * qx[None, :] + inv[0, 1] * qy[:, None]
        py = inv[1, 0] * qx[None, :] + inv[1, 1] * qy[:, None]
        col = np.floor((px - g.origin_x) / g.resolution).astype(np.int64)
        row = np.floor((py - g.origin_y) / g.resolution).astype(np.int64)
        inside = (col >= 0) & (col < g.width) & (row >= 0) & (row < g.height)
        src = (row * g.width + col)[inside]
        mask = np.zeros((g.height, g.width), bool)
        mask[inside] = raster.mask.ravel()[src]
        ok = inside.copy()
        if valid is not None:
            ok[inside] = valid.ravel()[src]
        return BevRaster(mask, g, raster.frame_id), ok


def augment_geometric(
    sample: Sample, rng: np.random.Generator, cfg: GeometricConfig = GeometricConfig()
) -> tuple[Sample, GeometricTransform]:
    """A randomly transformed sample and the transform used (train only).

    Points (then per-point noise, if any), boxes, rasters (with their valid masks) and
    t_ego_from_cav (so origins) get the same transform; points and boxes are then cropped to
    sample.crop again (by centre for boxes) and box_num_points recounted.
    """
    from gevbev_core.data.sample import count_points_in_boxes  # sample.py imports this module

    tf = GeometricTransform.sample(rng, cfg)
    pts = np.asarray(tf.apply_points(sample.points), np.float32)
    if cfg.point_noise_sigma > 0:
        pts += rng.normal(0.0, cfg.point_noise_sigma, pts.shape).astype(np.float32)
    keep = sample.crop.contains(pts)
    pts, intensity = pts[keep], sample.intensity[keep]
    boxes = tf.apply_boxes(sample.boxes)
    boxes = boxes.select(sample.crop.contains_xy(boxes.data))
    road = vehicles = road_valid = vehicles_valid = None
    if sample.road is not None:
        road, road_valid = tf.apply_raster(sample.road, sample.road_valid)
    if sample.vehicles is not None:
        vehicles, vehicles_valid = tf.apply_raster(sample.vehicles, sample.vehicles_valid)
    out = replace(
        sample,
        t_ego_from_cav=tf.matrix @ sample.t_ego_from_cav,
        points=pts,
        intensity=intensity,
        cav_index=sample.cav_index[keep],
        boxes=boxes,
        box_num_points=count_points_in_boxes(pts[intensity >= 0], boxes.data),
        road=road,
        vehicles=vehicles,
        road_valid=road_valid,
        vehicles_valid=vehicles_valid,
    )
    return out, tf
