"""Model input samples: one frame's CAVs fused in the ego's sensor frame, with ground truth."""

# Frames: every array of a Sample is in the ego's LiDAR sensor frame (REP-103), called "ego"
# below; T_ego_from_cav maps CAV k's sensor frame into it (k = 0 is the ego, identity).
# Ground truth: the union of the objects every used CAV saw (OPV2V lists only vehicles hit by a
# CAV's own LiDAR), deduplicated by id (first CAV wins), moved to the ego frame with the TRUE
# poses, minus the ego's own vehicle, cropped by centre. Localization noise perturbs only what
# the model believes about the cooperative CAVs (where their points land), never the GT.

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from gevbev_core.boxes.ego import ego_box_index
from gevbev_core.data.augment import FreeSpaceConfig, affine_points, free_space_points
from gevbev_core.data.types import F32, F64, BevRaster, Boxes3D, CavFrame, ScenarioFrame
from gevbev_core.errors import ConfigError

__all__ = [
    "MIN_BOX_POINTS",
    "CropRange",
    "Sample",
    "bev_box_query",
    "build_sample",
    "count_points_in_boxes",
    "ego_only",
]

#: GT boxes with this many points inside or fewer are not trained on (paper, Detection Head).
MIN_BOX_POINTS = 3
I64 = NDArray[np.int64]
Fl = NDArray[np.floating]


@dataclass(frozen=True)
class CropRange:
    """Half-open range [lo, hi) per axis (m) of the points kept, in the ego frame.

    Defaults: the OPV2V range of the paper, x, y in [-50, 50), z in [-3, 3).
    """

    x: tuple[float, float] = (-50.0, 50.0)
    y: tuple[float, float] = (-50.0, 50.0)
    z: tuple[float, float] = (-3.0, 3.0)

    def __post_init__(self) -> None:
        for name in ("x", "y", "z"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ConfigError(f"CropRange.{name}: need lo < hi, got ({lo}, {hi})")

    def contains_xy(self, xy: Fl) -> NDArray[np.bool_]:
        """Bool[N]: the point xy float[N, >=2] lies in the x and y ranges."""
        return np.asarray(
            (xy[:, 0] >= self.x[0])
            & (xy[:, 0] < self.x[1])
            & (xy[:, 1] >= self.y[0])
            & (xy[:, 1] < self.y[1]),
            np.bool_,
        )

    def contains(self, xyz: Fl) -> NDArray[np.bool_]:
        """Bool[N]: the point xyz float[N, 3] lies in all three ranges."""
        return self.contains_xy(xyz) & (xyz[:, 2] >= self.z[0]) & (xyz[:, 2] < self.z[1])


@dataclass(frozen=True)
class Sample:
    """What the model trains and evaluates on: one frame, all arrays in the ego frame `frame_id`.

    points float32[N, 3], intensity float32[N] (free-space points: -1), cav_index int64[N]
    (which CAV measured the point, 0 = ego, an index into cav_ids / t_ego_from_cav).
    t_ego_from_cav float64[K, 4, 4]: CAV k's sensor frame -> ego frame as the model believes it
    (with localization noise if any; after geometric augmentation an affine map that may scale
    and mirror). boxes: GT in the ego frame; box_num_points int64[M]: real (non-free-space)
    points of the sample inside each box (build_sample, ego_only and augment_geometric recount).
    road / vehicles: the ego's BEV ground truth (None when the dataset has none);
    road_valid / vehicles_valid bool[H, W]: cells whose value is known (None: all; geometric
    augmentation rotates part of the raster in from outside the original one).
    """

    scenario: str
    frame_index: int
    stamp_ns: int
    frame_id: str
    cav_ids: tuple[str, ...]
    t_ego_from_cav: F64
    points: F32
    intensity: F32
    cav_index: I64
    boxes: Boxes3D
    box_num_points: I64
    road: BevRaster | None = None
    vehicles: BevRaster | None = None
    road_valid: NDArray[np.bool_] | None = None
    vehicles_valid: NDArray[np.bool_] | None = None
    crop: CropRange = field(default_factory=CropRange)

    def __post_init__(self) -> None:
        n, k = self.points.shape[0], len(self.cav_ids)
        checks = (
            (self.points.ndim == 2 and self.points.shape[1] == 3, "points must be [N, 3]"),
            (self.points.dtype == np.float32, "points must be float32"),
            (
                self.intensity.shape == (n,) and self.intensity.dtype == np.float32,
                "intensity must be float32[N]",
            ),
            (self.cav_index.shape == (n,), "cav_index must be [N]"),
            (self.t_ego_from_cav.shape == (k, 4, 4), "t_ego_from_cav must be [K, 4, 4]"),
            (self.box_num_points.shape == (len(self.boxes),), "box_num_points must be [M]"),
            (
                n == 0 or (self.cav_index.min() >= 0 and self.cav_index.max() < k),
                "cav_index must index cav_ids",
            ),
        )
        for ok, what in checks:
            if not ok:
                raise ValueError(f"Sample {self.scenario}/{self.frame_index}: {what}")
        for name in ("road", "vehicles"):
            raster, valid = getattr(self, name), getattr(self, f"{name}_valid")
            if valid is not None and (raster is None or valid.shape != raster.mask.shape):
                raise ValueError(f"Sample: {name}_valid must be [H, W] like {name}")

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def num_cavs(self) -> int:
        return len(self.cav_ids)

    @property
    def origins(self) -> F64:
        """Float64[K, 3]: each CAV's LiDAR origin in the ego frame (rays start there)."""
        return np.ascontiguousarray(self.t_ego_from_cav[:, :3, 3])

    @property
    def is_free_space(self) -> NDArray[np.bool_]:
        """Bool[N]: free-space augmentation points (intensity -1)."""
        return np.asarray(self.intensity < 0, np.bool_)

    def trainable_boxes(self, min_points: int = MIN_BOX_POINTS) -> NDArray[np.bool_]:
        """Bool[M]: boxes with more than `min_points` points inside."""
        return np.asarray(self.box_num_points > min_points, np.bool_)


# ------------------------------------------------------------------------------ box queries


def _box_candidates(xy: F64, boxes: F64, margin: float) -> Iterator[tuple[int, NDArray[np.intp]]]:
    """(box n, indices of the points inside n's footprint grown by `margin` as an AABB).

    The points are bucketed on x strips (an O(N) radix sort of int16 strip numbers), then each
    box looks at its own strips: the loop runs over boxes, never over points.
    """
    if len(xy) == 0 or len(boxes) == 0:
        return
    x0 = float(xy[:, 0].min())
    strip = max(1.0, (float(xy[:, 0].max()) - x0) / 30000.0)
    key = np.floor((xy[:, 0] - x0) / strip).astype(np.int16)
    order = np.argsort(key, kind="stable")
    skey = key[order]
    c, s = np.abs(np.cos(boxes[:, 6])), np.abs(np.sin(boxes[:, 6]))
    hx = 0.5 * (boxes[:, 3] * c + boxes[:, 4] * s) + margin
    hy = 0.5 * (boxes[:, 3] * s + boxes[:, 4] * c) + margin
    k_lo = np.clip(np.floor((boxes[:, 0] - hx - x0) / strip), -1, 32000).astype(np.int16)
    k_hi = np.clip(np.floor((boxes[:, 0] + hx - x0) / strip), -1, 32000).astype(np.int16)
    lo = np.searchsorted(skey, k_lo, side="left")
    hi = np.searchsorted(skey, k_hi, side="right")
    for n in range(len(boxes)):
        idx = order[lo[n] : hi[n]]
        near = np.abs(xy[idx, 0] - boxes[n, 0]) <= hx[n]
        near &= np.abs(xy[idx, 1] - boxes[n, 1]) <= hy[n]
        idx = idx[near]
        if idx.size:
            yield n, idx


def _local(xy: F64, box: F64) -> tuple[F64, F64]:
    """Coordinates of xy float[P, 2] along the box's length and width axes."""
    c, s = np.cos(box[6]), np.sin(box[6])
    dx, dy = xy[:, 0] - box[0], xy[:, 1] - box[1]
    return c * dx + s * dy, -s * dx + c * dy


def count_points_in_boxes(xyz: Fl, boxes: Fl) -> I64:
    """Int64[M]: points of xyz float[N, 3] inside each box float[M, 7] (boundary included).

    Same rule as gevbev_core.boxes.points_in_boxes, without its [N, M] matrix.
    """
    b = np.asarray(boxes, np.float64).reshape(-1, 7)
    p = np.asarray(xyz, np.float64).reshape(-1, 3)
    out = np.zeros(len(b), np.int64)
    for n, idx in _box_candidates(p[:, :2], b, 0.0):
        u, v = _local(p[idx, :2], b[n])
        inside = (np.abs(u) <= b[n, 3] / 2) & (np.abs(v) <= b[n, 4] / 2)
        inside &= np.abs(p[idx, 2] - b[n, 2]) <= b[n, 5] / 2
        out[n] = int(np.count_nonzero(inside))
    return out


def bev_box_query(xy: Fl, boxes: Fl, margin: float) -> tuple[NDArray[np.intp], F64]:
    """BEV relation of points xy float[P, 2] to boxes float[M, 7].

    Returns inside intp[P] (a box whose footprint holds the point, boundary included; the last
    such box when boxes overlap; -1: none) and distance float64[P] (m) from the point to the
    nearest footprint (0 inside; inf when no footprint is within `margin`).
    """
    p = np.asarray(xy, np.float64).reshape(-1, 2)
    b = np.asarray(boxes, np.float64).reshape(-1, 7)
    inside = np.full(len(p), -1, np.intp)
    dist = np.full(len(p), np.inf)
    for n, idx in _box_candidates(p, b, margin):
        u, v = _local(p[idx], b[n])
        d = np.hypot(
            np.maximum(np.abs(u) - b[n, 3] / 2, 0), np.maximum(np.abs(v) - b[n, 4] / 2, 0)
        )
        near = d <= margin
        hit, d = idx[near], d[near]
        dist[hit] = np.minimum(dist[hit], d)  # hit is duplicate-free within one box
        inside[hit[d == 0]] = n
    return inside, dist


# --------------------------------------------------------------------------- sample assembly


def _rot_z(yaw: float) -> F64:
    c, s = np.cos(yaw), np.sin(yaw)
    r = np.eye(4)
    r[:2, :2] = [[c, -s], [s, c]]
    return r


def _noisy_pose(pose: F64, sigma_t: float, sigma_deg: float, rng: np.random.Generator) -> F64:
    # OpenCOOD's localization-error model: Gaussian x, y and yaw errors of the pose, the yaw
    # error turning the sensor about its own position.
    dx, dy = rng.normal(0.0, sigma_t, 2) if sigma_t > 0 else (0.0, 0.0)
    dyaw = float(np.deg2rad(rng.normal(0.0, sigma_deg))) if sigma_deg > 0 else 0.0
    out = pose.copy()
    out[:3, :3] = _rot_z(dyaw)[:3, :3] @ pose[:3, :3]
    out[:2, 3] += (dx, dy)
    return out


def build_sample(
    frame: ScenarioFrame,
    *,
    cavs: int | None = None,
    loc_noise: tuple[float, float] = (0.0, 0.0),
    rng: np.random.Generator | None = None,
    crop: CropRange | None = None,
    free_space: FreeSpaceConfig | None = None,
    com_range: float | None = None,
    ego_match_radius: float = 1.0,
    gt_from_all_cavs: bool = False,
) -> Sample:
    """Fuse the CAVs of `frame` into one Sample in the ego's sensor frame.

    cavs: how many CAVs, in frame order (ego first; None: all, 1: ego only); com_range (m):
    then drop cooperative CAVs whose LiDAR is farther than this from the ego's (None: keep).
    loc_noise: (translation sigma m, rotation sigma deg) of Gaussian x, y, yaw errors of the
    COOPERATIVE CAVs' poses (needs rng). free_space: add free-space points per CAV in its own
    sensor frame before cropping (so hits outside the crop still contribute). The ego's own
    vehicle = the GT box whose BEV centre is nearest the ego's true_ego_pose, if within
    ego_match_radius (m); it is removed. Boxes are kept when their centre is inside the crop's
    x, y range. gt_from_all_cavs: the GT is what every CAV of the frame saw, used or not (a
    single-CAV training sample learns every vehicle the CAVs see).
    """
    crop = crop or CropRange()
    sigma_t, sigma_deg = loc_noise
    if sigma_t < 0 or sigma_deg < 0:
        raise ConfigError(f"build_sample: loc_noise sigmas must be >= 0, got {loc_noise}")
    if (sigma_t > 0 or sigma_deg > 0) and rng is None:
        raise ConfigError("build_sample: loc_noise > 0 needs rng (a numpy Generator)")
    if cavs is not None and cavs < 1:
        raise ConfigError(f"build_sample: cavs must be >= 1 or None, got {cavs}")
    if not frame.cavs:
        raise ValueError(f"build_sample: {frame.scenario}/{frame.frame_index} has no CAVs")
    ego = frame.ego
    used = list(frame.cavs[: cavs if cavs is not None else len(frame.cavs)])
    if com_range is not None:
        d = [np.linalg.norm(c.lidar_pose[:2, 3] - ego.lidar_pose[:2, 3]) for c in used]
        used = [c for c, di in zip(used, d, strict=True) if c is ego or di <= com_range]
    ego_from_map: F64 = np.linalg.inv(ego.lidar_pose).astype(np.float64)

    pts, its, idx, tfs = [], [], [], []
    for k, cav in enumerate(used):
        pose = cav.lidar_pose
        if k > 0 and (sigma_t > 0 or sigma_deg > 0):
            assert rng is not None
            pose = _noisy_pose(pose, sigma_t, sigma_deg, rng)
        t = np.eye(4) if k == 0 else ego_from_map @ pose
        xyz, inten = cav.points.xyz, cav.points.intensity
        if free_space is not None:
            fs = free_space_points(xyz, free_space)
            xyz = np.concatenate([xyz, fs])
            inten = np.concatenate([inten, np.full(len(fs), -1.0, np.float32)])
        moved = affine_points(t, xyz) if k else xyz
        keep = crop.contains(moved)
        pts.append(np.asarray(moved[keep], np.float32))
        its.append(inten[keep])
        idx.append(np.full(int(keep.sum()), k, np.int64))
        tfs.append(t)
    points = np.concatenate(pts)
    intensity = np.concatenate(its)

    seen_by = list(frame.cavs) if gt_from_all_cavs else used
    boxes = _gt_boxes(frame, seen_by, ego_from_map, ego_match_radius, crop)
    real = intensity >= 0
    return Sample(
        scenario=frame.scenario,
        frame_index=frame.frame_index,
        stamp_ns=frame.stamp_ns,
        frame_id=ego.points.frame_id,
        cav_ids=tuple(c.cav_id for c in used),
        t_ego_from_cav=np.stack(tfs),
        points=points,
        intensity=intensity,
        cav_index=np.concatenate(idx),
        boxes=boxes,
        box_num_points=count_points_in_boxes(points[real], boxes.data),
        road=ego.road,
        vehicles=ego.vehicles,
        crop=crop,
    )


def _gt_boxes(
    frame: ScenarioFrame,
    cav_frames: list[CavFrame],
    ego_from_map: F64,
    ego_match_radius: float,
    crop: CropRange,
) -> Boxes3D:
    fid = frame.ego.points.frame_id
    data = np.concatenate([c.objects.data for c in cav_frames]).reshape(-1, 7)
    ids = np.concatenate([c.objects.ids for c in cav_frames]).astype(np.int64)
    labels = np.concatenate([c.objects.labels for c in cav_frames]).astype(np.uint8)
    # Dedupe by id, first CAV (the ego) first; unknown ids (-1) cannot be matched: all kept.
    _, first = np.unique(ids, return_index=True)
    keep = np.zeros(len(ids), bool)
    keep[first] = True
    keep |= ids < 0
    data, ids, labels = data[keep], ids[keep], labels[keep]
    j = ego_box_index(data[:, :2], frame.ego.true_ego_pose[:2, 3], ego_match_radius)
    if j is not None:
        data, ids, labels = (np.delete(a, j, axis=0) for a in (data, ids, labels))
    boxes = Boxes3D(data, "map", ids, labels).transformed(ego_from_map, fid)
    return boxes.select(crop.contains_xy(boxes.data))


def ego_only(sample: Sample) -> Sample:
    """The ego's part of a sample (cav_index == 0): same GT boxes and rasters, box point counts
    recounted from the ego's points alone."""
    keep = sample.cav_index == 0
    points, intensity = sample.points[keep], sample.intensity[keep]
    return replace(
        sample,
        cav_ids=sample.cav_ids[:1],
        t_ego_from_cav=sample.t_ego_from_cav[:1].copy(),
        points=points,
        intensity=intensity,
        cav_index=sample.cav_index[keep],
        box_num_points=count_points_in_boxes(points[intensity >= 0], sample.boxes.data),
    )
