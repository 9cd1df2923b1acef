"""Typed containers for point clouds, boxes, BEV rasters and multi-CAV frames (REP-103)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

#: Box label ids, shared with gevbev_msgs/BoxArray.
LABEL_CAR, LABEL_VAN, LABEL_TRUCK, LABEL_BUS, LABEL_UNKNOWN = 0, 1, 2, 3, 255
LABEL_NAMES = {LABEL_CAR: "car", LABEL_VAN: "van", LABEL_TRUCK: "truck", LABEL_BUS: "bus"}


def _check(cond: bool, what: str) -> None:
    if not cond:
        raise ValueError(what)


@dataclass(frozen=True)
class GridSpec:
    """A regular BEV grid: cell (r, c) centre = (origin_x + (c+.5)*res, origin_y + (r+.5)*res).

    Rows run along +y, columns along +x; cells are numbered row-major (r * width + c), as in
    gevbev_msgs/GridSpec. The frame is the one of whatever holds the grid.
    """

    resolution: float
    width: int
    height: int
    origin_x: float
    origin_y: float

    def __post_init__(self) -> None:
        _check(self.resolution > 0, f"GridSpec.resolution must be > 0, got {self.resolution}")
        _check(self.width > 0 and self.height > 0, "GridSpec width and height must be > 0")

    @staticmethod
    def centered(extent: float, resolution: float) -> GridSpec:
        """Square grid over [-extent, extent]^2, e.g. centered(50.0, 0.4) -> 250 x 250."""
        n = round(2 * extent / resolution)
        return GridSpec(resolution, n, n, -extent, -extent)

    @property
    def num_cells(self) -> int:
        return self.width * self.height

    def cell_centers(self) -> F64:
        """Float64[H*W, 2] (x, y) of every cell centre, row-major."""
        xs = self.origin_x + (np.arange(self.width) + 0.5) * self.resolution
        ys = self.origin_y + (np.arange(self.height) + 0.5) * self.resolution
        gx, gy = np.meshgrid(xs, ys)
        return np.stack([gx.ravel(), gy.ravel()], axis=1)

    def cell_of(self, xy: NDArray[np.floating]) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
        """Row-major cell index [N] of points xy [N, 2] and a mask [N] of those inside."""
        c = np.floor((xy[:, 0] - self.origin_x) / self.resolution).astype(np.int64)
        r = np.floor((xy[:, 1] - self.origin_y) / self.resolution).astype(np.int64)
        inside = (c >= 0) & (c < self.width) & (r >= 0) & (r < self.height)
        return np.where(inside, r * self.width + c, -1), inside


@dataclass(frozen=True)
class PointCloud:
    """LiDAR points in `frame_id`: xyz float32[N, 3] (m), intensity float32[N] in [0, 1].

    Free-space augmentation points carry intensity -1.
    """

    xyz: F32
    intensity: F32
    frame_id: str

    def __post_init__(self) -> None:
        _check(
            self.xyz.ndim == 2 and self.xyz.shape[1] == 3,
            f"xyz must be [N, 3], got {self.xyz.shape}",
        )
        _check(self.intensity.shape == (self.xyz.shape[0],), "intensity must be [N] like xyz")
        _check(
            self.xyz.dtype == np.float32 and self.intensity.dtype == np.float32, "float32 arrays"
        )

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


@dataclass(frozen=True)
class Boxes3D:
    """Oriented 3D boxes in `frame_id`: data float64[N, 7] = x, y, z, l, w, h, yaw.

    (x, y, z) is the box centre, (l, w, h) full sizes along the box's own x, y, z, yaw in rad
    about +z (REP-103, counter-clockwise). ids int64[N] (-1 unknown), labels uint8[N] (LABEL_*).
    """

    data: F64
    frame_id: str
    ids: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    labels: NDArray[np.uint8] = field(default_factory=lambda: np.zeros(0, np.uint8))

    def __post_init__(self) -> None:
        _check(
            self.data.ndim == 2 and self.data.shape[1] == 7,
            f"boxes must be [N, 7], got {self.data.shape}",
        )
        n = self.data.shape[0]
        if self.ids.shape[0] != n:
            object.__setattr__(self, "ids", np.full(n, -1, np.int64))
        if self.labels.shape[0] != n:
            object.__setattr__(self, "labels", np.full(n, LABEL_CAR, np.uint8))

    @staticmethod
    def empty(frame_id: str) -> Boxes3D:
        return Boxes3D(np.zeros((0, 7)), frame_id)

    def __len__(self) -> int:
        return int(self.data.shape[0])

    def transformed(self, t_new_from_old: F64, frame_id: str) -> Boxes3D:
        """Boxes expressed in another frame; t_new_from_old is a 4x4 rigid transform.

        Only the rotation about z enters the yaw (boxes stay upright).
        """
        d = self.data.copy()
        d[:, :3] = d[:, :3] @ t_new_from_old[:3, :3].T + t_new_from_old[:3, 3]
        d[:, 6] = wrap_angle(d[:, 6] + np.arctan2(t_new_from_old[1, 0], t_new_from_old[0, 0]))
        return Boxes3D(d, frame_id, self.ids.copy(), self.labels.copy())

    def select(self, mask: NDArray[np.bool_]) -> Boxes3D:
        return Boxes3D(self.data[mask], self.frame_id, self.ids[mask], self.labels[mask])


def wrap_angle(a: NDArray[np.floating]) -> F64:
    """Angles wrapped to [-pi, pi)."""
    return np.asarray((np.asarray(a, np.float64) + np.pi) % (2 * np.pi) - np.pi, np.float64)


@dataclass(frozen=True)
class BevRaster:
    """Boolean BEV ground truth of one layer on `grid` in `frame_id` (mask[H, W], row = y)."""

    mask: NDArray[np.bool_]
    grid: GridSpec
    frame_id: str

    def __post_init__(self) -> None:
        _check(
            self.mask.shape == (self.grid.height, self.grid.width), "mask must be [H, W] of grid"
        )


@dataclass(frozen=True)
class CavFrame:
    """One CAV at one frame, REP-103 frames throughout.

    lidar_pose: float64[4, 4], sensor frame `points.frame_id` -> world "map".
    true_ego_pose / noisy_ego_pose: float64[4, 4], vehicle frame -> "map" (GNSS-noisy for the
    latter, as OPV2V's predicted_ego_pos). objects: boxes in "map" seen by this CAV's LiDAR.
    road / vehicles: optional BEV ground truth in the sensor frame (None when the dataset has
    none).
    object_speeds: optional float64[N] speed (m/s) of each row of `objects` (None: unknown).
    """

    cav_id: str
    frame_index: int
    stamp_ns: int
    lidar_pose: F64
    points: PointCloud
    objects: Boxes3D
    true_ego_pose: F64
    noisy_ego_pose: F64
    ego_speed: float  # m/s
    road: BevRaster | None = None
    vehicles: BevRaster | None = None
    object_speeds: F64 | None = None

    def __post_init__(self) -> None:
        for name in ("lidar_pose", "true_ego_pose", "noisy_ego_pose"):
            _check(getattr(self, name).shape == (4, 4), f"CavFrame.{name} must be 4x4")
        if self.object_speeds is not None:
            _check(
                self.object_speeds.shape == (len(self.objects),),
                "CavFrame.object_speeds must be [N] like objects",
            )


@dataclass(frozen=True)
class ScenarioFrame:
    """All CAVs of a scenario at one frame; cavs[0] is the ego (first CAV id in sorted order)."""

    scenario: str
    frame_index: int
    stamp_ns: int
    cavs: tuple[CavFrame, ...]

    @property
    def ego(self) -> CavFrame:
        return self.cavs[0]


FRAME_PERIOD_NS = 100_000_000  # LiDAR frames at 10 Hz
# OPV2V frame ids count CARLA ticks of 0.05 s (20 Hz); the LiDAR frames are every other tick,
# so consecutive ids differ by 2 (000068, 000070, ...).
FRAME_TICK_NS = 50_000_000


def lidar_frame_id(cav_id: str) -> str:
    """Frame id of a CAV's LiDAR sensor frame, e.g. "cav_641/lidar" (dataset readers use it)."""
    return f"cav_{cav_id}/lidar"


def base_link_frame_id(cav_id: str) -> str:
    """Frame id of a CAV's vehicle frame (REP 105 base_link), e.g. "cav_641/base_link"."""
    return f"cav_{cav_id}/base_link"


def stamp_from_frame_index(
    frame_index: int, first_index: int = 0, tick_ns: int = FRAME_TICK_NS
) -> int:
    """Nanosecond stamp of a frame id, relative to the first frame (OPV2V: 0.05 s ticks)."""
    return (frame_index - first_index) * tick_ns
