"""Synthetic OPV2V scenarios: town + traffic + LiDAR per CAV, written in the OPV2V layout."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from gevbev_core.data.bev_png import write_hd_map
from gevbev_core.data.opv2v import LidarSetup, write_cav_frame, write_data_protocol
from gevbev_core.data.synth.lidar import SENSOR_MODELS, LidarSpec, SensorModel, raycast, to_points
from gevbev_core.data.synth.raster import road_raster, vehicle_raster
from gevbev_core.data.synth.town import Town, make_town
from gevbev_core.data.synth.traffic import Traffic, simulate, vehicle_primitives
from gevbev_core.data.types import (
    F64,
    FRAME_PERIOD_NS,
    BevRaster,
    Boxes3D,
    CavFrame,
    GridSpec,
    PointCloud,
    lidar_frame_id,
    wrap_angle,
)
from gevbev_core.errors import ConfigError

#: LiDAR height above the vehicle frame's origin (the ground point under the vehicle centre).
LIDAR_HEIGHT = 1.9
BEV_GRID = GridSpec.centered(50.0, 0.2)
#: OPV2V frame ids count CARLA ticks (20 Hz); LiDAR frames are every other tick (10 Hz).
FRAME_STEP = 2


@dataclass(frozen=True)
class SynthScenario:
    """Everything needed to render the frames of one synthetic scenario.

    paint float64[V]: vehicle reflectivities; gnss float64[T, K, 3]: (dx, dy, dyaw) GNSS error
    of each CAV per frame (m, m, rad); first_frame: OPV2V frame id of frame 0.
    """

    name: str
    seed: int
    town: Town
    traffic: Traffic
    lidar: LidarSpec
    first_frame: int
    paint: F64
    gnss: F64

    @property
    def frames(self) -> int:
        return int(self.traffic.states.shape[0])

    def cav_ids(self) -> list[str]:
        return [str(int(self.traffic.ids[i])) for i in self.traffic.cavs]


#: The splits of `gevbev synth` (OPV2V's names), in the order of their seed blocks.
SPLITS = ("train", "validate", "test")
#: Each split owns one block of this many town seeds: split k's seeds are in
#: [k * SEED_BLOCK, (k + 1) * SEED_BLOCK).
SEED_BLOCK = 2**32
_NAME_START = dt.datetime(2021, 8, 16, 8, 0, 0)


def _split_index(split: str) -> int:
    if split not in SPLITS:
        raise ConfigError(f"split must be one of {SPLITS}, got {split!r}")
    return SPLITS.index(split)


def _check_seed(seed: int, index: int) -> None:
    if seed < 0 or index < 0:
        raise ConfigError(f"seed and scenario index must be >= 0, got seed {seed}, index {index}")


def scenario_seed(split: str, seed: int, index: int) -> int:
    """The town seed of scenario `index` of split `split` generated with `seed`.

    Split k of SPLITS draws its seeds from its own block [k * SEED_BLOCK, (k + 1) * SEED_BLOCK)
    (offset + a 32-bit hash of (seed, index)), so a train, a validate and a test town never
    share a seed, whatever seed and index. The train block keeps the seeds of the scheme
    before splits had blocks, so training sets made then (the shipped weights') regenerate
    unchanged.
    """
    k = _split_index(split)
    _check_seed(seed, index)
    return k * SEED_BLOCK + int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def scenario_names(seed: int, count: int, split: str = "train") -> list[str]:
    """OPV2V-style names ("2021_08_18_19_48_05"), increasing, derived from the seed.

    The seconds of every name are congruent to SPLITS.index(split) modulo 3, so names of
    different splits never coincide either (consecutive names are >= 3 minutes apart).
    """
    k = _split_index(split)
    _check_seed(seed, 0)
    tag = [seed, 0x5CE2] if k == 0 else [seed, 0x5CE2, k]
    rng = np.random.default_rng(np.random.SeedSequence(tag))
    t = _NAME_START + dt.timedelta(seconds=int(rng.integers(0, 20 * 86400)))
    out = []
    for _ in range(count):
        named = t + dt.timedelta(seconds=k - t.second % 3)
        out.append(named.strftime("%Y_%m_%d_%H_%M_%S"))
        t += dt.timedelta(seconds=int(rng.integers(180, 3600)))
    return out


def _gnss(rng: np.random.Generator, frames: int, cavs: int) -> F64:
    # Temporally correlated (AR(1), rho 0.9 per frame) errors of 0.2-0.5 m / 0.2-0.5 deg.
    sig = np.stack(
        [rng.uniform(0.2, 0.5, cavs)] * 2 + [np.radians(rng.uniform(0.2, 0.5, cavs))], axis=1
    )
    rho = 0.9
    e = np.zeros((frames, cavs, 3))
    e[0] = rng.normal(0, 1, (cavs, 3)) * sig
    for f in range(1, frames):
        e[f] = rho * e[f - 1] + np.sqrt(1 - rho**2) * rng.normal(0, 1, (cavs, 3)) * sig
    return e


def make_scenario(
    seed: int,
    *,
    frames: int,
    cavs: int,
    beams: int = 64,
    lidar: SensorModel = "carla",
    name: str | None = None,
) -> SynthScenario:
    """Town, traffic and sensor set-up of one scenario (deterministic in `seed`, a town seed
    such as scenario_seed gives); lidar: the sensor model (synth.lidar: CARLA's ray-cast LiDAR,
    as OPV2V, or the material model)."""
    if frames < 1:
        raise ConfigError(f"frames must be >= 1, got {frames}")
    if not 1 <= cavs <= 5:
        raise ConfigError(f"cavs must be in 1..5, got {cavs}")
    spec = LidarSpec.beams(beams, lidar)
    town = make_town(seed)
    traffic = simulate(town, seed, frames, cavs)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5E7]))
    first = 68 + FRAME_STEP * int(rng.integers(0, 100))
    paint = rng.uniform(0.3, 0.9, len(traffic.ids))
    return SynthScenario(
        name or scenario_names(seed, 1)[0],
        seed,
        town,
        traffic,
        spec,
        first,
        paint,
        _gnss(rng, frames, cavs),
    )


def _pose(x: float, y: float, z: float, yaw: float) -> F64:
    t = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:3, 3] = (x, y, z)
    return t


def render_frame(sc: SynthScenario, k: int) -> tuple[CavFrame, ...]:
    """The CAV frames (ego first) of frame k: ray-cast points, seen objects, poses, rasters."""
    tr = sc.traffic
    st = tr.states[k]
    prims = sc.town.static + vehicle_primitives(st, tr.sizes, tr.labels, sc.paint)
    boxes_bev = np.concatenate([st[:, :2], tr.sizes[:, :2], st[:, 2:3]], axis=1)
    out = []
    for j, vi in enumerate(tr.cavs):
        cav_id = str(int(tr.ids[vi]))
        fid = lidar_frame_id(cav_id)
        x, y, yaw, speed = (float(v) for v in st[vi])
        ego = _pose(x, y, 0.0, yaw)
        lidar_pose = ego @ _pose(0.0, 0.0, LIDAR_HEIGHT, 0.0)
        dx, dy, dyaw = sc.gnss[k, j]
        noisy = _pose(x + dx, y + dy, 0.0, yaw + dyaw)
        rng = np.random.default_rng(np.random.SeedSequence([sc.seed, 0x11DA, k, j]))
        hits = raycast(lidar_pose[:3, 3], yaw, sc.lidar, prims, sc.town.ground, exclude_owner=vi)
        scan = to_points(hits, sc.lidar, rng)
        seen = np.unique(scan.owner[scan.owner >= 0])
        seen = seen[seen != vi]
        data = np.concatenate(
            [
                st[seen, :2],
                tr.sizes[seen, 2:3] / 2,
                tr.sizes[seen],
                wrap_angle(st[seen, 2])[:, None],
            ],
            axis=1,
        ).reshape(-1, 7)
        objects = Boxes3D(data, "map", tr.ids[seen].copy(), tr.labels[seen].copy())
        others = np.delete(boxes_bev, vi, axis=0)
        out.append(
            CavFrame(
                cav_id=cav_id,
                frame_index=sc.first_frame + FRAME_STEP * k,
                stamp_ns=k * FRAME_PERIOD_NS,
                lidar_pose=lidar_pose,
                points=PointCloud(scan.xyz, scan.intensity, fid),
                objects=objects,
                true_ego_pose=ego,
                noisy_ego_pose=noisy,
                ego_speed=speed,
                road=road_raster(sc.town, BEV_GRID, lidar_pose, fid),
                vehicles=vehicle_raster(others, BEV_GRID, lidar_pose, fid),
                object_speeds=st[seen, 3].copy(),
            )
        )
    return tuple(out)


def lidar_setup(spec: LidarSpec) -> LidarSetup:
    """The data_protocol.yaml LiDAR block of a sensor: CARLA's attributes as OPV2V records
    them, or the material model's layout (its drop-off follows no CARLA attribute)."""
    a = spec.carla
    if a is not None:
        return LidarSetup(
            channels=a.channels,
            range=a.range,
            points_per_second=a.points_per_second,
            rotation_frequency=a.rotation_frequency,
            upper_fov=a.upper_fov,
            lower_fov=a.lower_fov,
            dropoff_general_rate=a.dropoff_general_rate,
            dropoff_intensity_limit=a.dropoff_intensity_limit,
            dropoff_zero_intensity=a.dropoff_zero_intensity,
            noise_stddev=a.noise_stddev,
            sensor_model="carla",
        )
    hz = 1e9 / FRAME_PERIOD_NS
    return LidarSetup(
        channels=len(spec.elevations_deg),
        range=spec.max_range,
        points_per_second=round(len(spec.elevations_deg) * spec.columns * hz),
        rotation_frequency=hz,
        upper_fov=float(spec.elevations_deg.max()),
        lower_fov=float(spec.elevations_deg.min()),
        dropoff_general_rate=spec.dropout,
        dropoff_intensity_limit=None,
        dropoff_zero_intensity=None,
        noise_stddev=spec.range_sigma,
        sensor_model="material",
    )


def hd_map(town: Town) -> BevRaster:
    """The town's road raster at 0.2 m in "map" (the ground truth for "road")."""
    grid, mask = town.road_raster_grid(0.2)
    return BevRaster(mask, grid, "map")


def generate(
    out_dir: Path,
    *,
    scenarios: int,
    frames: int,
    cavs: int,
    seed: int,
    beams: int = 64,
    lidar: SensorModel = "carla",
    split: str = "train",
    points_format: Literal["pcd", "bin"] = "pcd",
    progress: bool = True,
) -> list[Path]:
    """Write `scenarios` OPV2V-format scenarios to out_dir/<split>/<name>/; their folders.

    Scenario i's town seed is scenario_seed(split, seed, i), its name scenario_names(seed,
    scenarios, split)[i]: towns and names of different splits never coincide. Each holds
    data_protocol.yaml, the HD map and <cav_id>/<ts:06d>.{pcd|bin,yaml,_bev.png}
    for `frames` 10 Hz frames of `cavs` CAVs, sensed by the `lidar` model (CARLA's ray-cast
    LiDAR by default, as OPV2V was recorded). Same arguments, same bytes.
    """
    if scenarios < 1:
        raise ConfigError(f"scenarios must be >= 1, got {scenarios}")
    if points_format not in ("pcd", "bin"):
        raise ConfigError(f"points format must be 'pcd' or 'bin', got {points_format!r}")
    if beams not in (32, 64):
        raise ConfigError(f"beams must be 32 or 64, got {beams}")
    if lidar not in SENSOR_MODELS:
        raise ConfigError(f"lidar must be one of {SENSOR_MODELS}, got {lidar!r}")
    names = scenario_names(seed, scenarios, split)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=scenarios * frames, unit="frame", desc="synth", dynamic_ncols=True)
    out: list[Path] = []
    setup = lidar_setup(LidarSpec.beams(beams, lidar))
    try:
        for i, name in enumerate(names):
            sseed = scenario_seed(split, seed, i)
            sc = make_scenario(
                sseed, frames=frames, cavs=cavs, beams=beams, lidar=lidar, name=name
            )
            d = Path(out_dir) / split / name
            write_data_protocol(
                d,
                town=f"synth_{sseed}",
                cav_ids=sc.cav_ids(),
                background_vehicles=len(sc.traffic.ids) - cavs,
                seed=sseed,
                lidar=setup,
                description=f"gevbev synthetic world, split {split}, seed {seed}, scenario {i}",
            )
            write_hd_map(d, hd_map(sc.town))
            for k in range(frames):
                for frame in render_frame(sc, k):
                    write_cav_frame(d, frame, points_format=points_format)
                if bar is not None:
                    bar.update(1)
            out.append(d)
    finally:
        if bar is not None:
            bar.close()
    return out
