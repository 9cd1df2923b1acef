"""Spinning LiDAR model: exact vectorised ray casting with per-primitive (beam, column) culling,
and two sensor models turning hits into points: CARLA's ray-cast LiDAR and a material model."""

# Two sensor models (SensorModel):
# - "carla": CARLA's sensor.lidar.ray_cast, the sensor OPV2V was recorded with (CARLA
#   RayCastLidar.cpp / RayCastSemanticLidar.cpp, Docs/ref_sensors.md). Lasers at
#   upper_fov - i (upper_fov - lower_fov) / (channels - 1); round(points_per_second *
#   delta_seconds / channels) rays per laser and tick over rotation_frequency * horizontal_fov *
#   delta_seconds degrees; a ray is dropped before it is cast with probability
#   dropoff_general_rate; intensity I = exp(-atmosphere_attenuation_rate * d), d the distance
#   of the hit from the sensor (no material, no incidence angle); then range noise
#   N(0, noise_stddev) along the ray; then a hit with I <= dropoff_intensity_limit is kept with
#   probability alpha I + beta, alpha = dropoff_zero_intensity / dropoff_intensity_limit,
#   beta = 1 - dropoff_zero_intensity (the code's rule; the header comment's alpha
#   (1 - zero) / limit is not what runs). CarlaLidar's defaults are OPV2V's recorded
#   attributes (data_protocol.yaml of OPV2V scenario 2021_08_18_19_48_05, kept in OpenCDA as
#   opencda/scenario_testing/config_yaml/opv2v_data_protocol_2021_08_18_19_48_05.yaml) and,
#   where OPV2V does not set one, CARLA's default (LidarDescription.h: horizontal_fov 360,
#   atmosphere_attenuation_rate 0.004 per m); fixed_delta_seconds 0.05 is OPV2V's world tick.
# - "material": a real sensor's look (e.g. V2V4Real's): intensity from the surface's
#   reflectivity and incidence angle, range- and intensity-dependent dropout, HDL-64E / HDL-32E
#   style beam layouts. Intensity separates road from grass here; a CARLA recording has no
#   such cue.

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from gevbev_core.data.synth.scene import REFLECTIVITY, GroundMap, Primitives
from gevbev_core.data.types import F32, F64
from gevbev_core.errors import ConfigError

_EPS = 1e-9
#: Sensor models: CARLA's ray-cast LiDAR (OPV2V) or the material model (a real sensor).
SensorModel = Literal["carla", "material"]
SENSOR_MODELS: tuple[SensorModel, ...] = ("carla", "material")


def hdl64_elevations() -> F64:
    """Float64[64] elevations (deg), HDL-64E-like: 32 beams +2 to -8.33, 32 to -24.8."""
    return np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.8, 32)])


def hdl32_elevations() -> F64:
    """Float64[32] elevations (deg), HDL-32E-like: uniform from +10.67 to -30.67."""
    return np.linspace(10.67, -30.67, 32)


@dataclass(frozen=True)
class CarlaLidar:
    """Attributes of CARLA's ray-cast LiDAR (blueprint sensor.lidar.ray_cast; metres, degrees,
    Hz) and the world tick delta_seconds (s). Defaults: OPV2V's sensor (module comment)."""

    channels: int = 64
    range: float = 120.0
    points_per_second: int = 1_300_000
    rotation_frequency: float = 20.0
    upper_fov: float = 2.0
    lower_fov: float = -25.0
    horizontal_fov: float = 360.0
    atmosphere_attenuation_rate: float = 0.004
    dropoff_general_rate: float = 0.1
    dropoff_intensity_limit: float = 0.7
    dropoff_zero_intensity: float = 0.15
    noise_stddev: float = 0.02
    delta_seconds: float = 0.05

    def __post_init__(self) -> None:
        if self.channels < 1 or self.range <= 0 or self.points_per_laser < 1:
            raise ConfigError(
                f"CarlaLidar: need channels >= 1, range > 0 and points_per_second * "
                f"delta_seconds >= channels, got {self}"
            )
        if self.horizontal_fov != 360.0 or self.rotation_frequency * self.delta_seconds != 1.0:
            raise ConfigError(
                "CarlaLidar: only a full 360 deg sweep per tick is rendered (horizontal_fov "
                f"360, rotation_frequency * delta_seconds = 1, as OPV2V); got {self}"
            )
        if not (self.dropoff_intensity_limit > 0 and 0 <= self.dropoff_zero_intensity <= 1):
            raise ConfigError(
                f"CarlaLidar: need dropoff_intensity_limit > 0 and dropoff_zero_intensity in "
                f"[0, 1], got {self}"
            )

    @property
    def points_per_laser(self) -> int:
        """Rays per laser and tick: points_per_second * delta_seconds / channels, rounded half
        away from zero (CARLA's FMath::RoundHalfFromZero)."""
        return int(np.floor(self.points_per_second * self.delta_seconds / self.channels + 0.5))

    def elevations(self) -> F64:
        """Float64[channels] laser elevations (deg), upper_fov first, evenly spaced."""
        if self.channels == 1:
            return np.array([self.upper_fov])
        step = (self.upper_fov - self.lower_fov) / (self.channels - 1)
        return self.upper_fov - step * np.arange(self.channels, dtype=np.float64)

    @staticmethod
    def beams(n: int) -> CarlaLidar:
        """OPV2V's 64-channel sensor, or a 32-channel one with the HDL-32E's vertical field of
        view (+10.67 to -30.67 deg) and the same rays per laser (horizontal resolution)."""
        if n == 64:
            return CarlaLidar()
        if n == 32:
            opv2v = CarlaLidar()
            return CarlaLidar(
                channels=32,
                upper_fov=10.67,
                lower_fov=-30.67,
                points_per_second=round(32 * opv2v.points_per_laser / opv2v.delta_seconds),
            )
        raise ConfigError(f"LiDAR beams must be 32 or 64, got {n}")


@dataclass(frozen=True)
class LidarSpec:
    """A 360 deg spinning LiDAR: elevations float64[B] (deg), `columns` azimuth steps.

    Column c looks at azimuth -pi + c * 2 pi / columns in the sensor frame (REP-103).
    carla: CARLA's attributes when the sensor is CARLA's ray-cast LiDAR (to_points then follows
    CARLA's rules; range_sigma, dropout and min_range are unused), None: the material model.
    """

    elevations_deg: F64
    columns: int = 1800
    max_range: float = 120.0
    min_range: float = 1.0
    range_sigma: float = 0.02
    dropout: float = 0.02
    carla: CarlaLidar | None = None

    @property
    def model(self) -> SensorModel:
        return "material" if self.carla is None else "carla"

    @staticmethod
    def beams(n: int, model: SensorModel = "material") -> LidarSpec:
        """The 64- or 32-beam sensor of a model: CARLA's (CarlaLidar.beams) or the material
        model's HDL-64E-like / HDL-32E-like one."""
        if model == "carla":
            return LidarSpec.from_carla(CarlaLidar.beams(n))
        if model != "material":
            raise ConfigError(f"LiDAR model must be one of {SENSOR_MODELS}, got {model!r}")
        if n == 64:
            return LidarSpec(hdl64_elevations())
        if n == 32:
            return LidarSpec(hdl32_elevations())
        raise ConfigError(f"LiDAR beams must be 32 or 64, got {n}")

    @staticmethod
    def from_carla(attributes: CarlaLidar) -> LidarSpec:
        """The ray layout of CARLA's sensor: its lasers, points_per_laser columns over 360 deg
        (CARLA's horizontal angles, mirrored into REP-103, are the same set), its range."""
        return LidarSpec(
            attributes.elevations(),
            columns=attributes.points_per_laser,
            max_range=attributes.range,
            min_range=0.0,
            range_sigma=attributes.noise_stddev,
            dropout=attributes.dropoff_general_rate,
            carla=attributes,
        )

    @cached_property
    def _directions(self) -> F64:
        el = np.radians(self.elevations_deg)[:, None]
        az = -np.pi + np.arange(self.columns) * (2 * np.pi / self.columns)
        return np.stack(
            np.broadcast_arrays(
                np.cos(el) * np.cos(az)[None], np.cos(el) * np.sin(az)[None], np.sin(el)
            ),
            axis=-1,
        )

    def directions(self) -> F64:
        """Float64[B, C, 3] unit ray directions in the sensor frame (do not modify)."""
        return self._directions


@dataclass(frozen=True)
class RayHits:
    """Nearest hit per ray of a scan, arrays [B, C]: range t (inf = none), |cos incidence|,
    reflectivity of the surface hit, and the owning vehicle index (-1 static or ground)."""

    t: F64
    cos: F64
    refl: F64
    owner: NDArray[np.int64]


def _rects(  # noqa: PLR0917
    sensor: F64,
    yaw: float,
    spec: LidarSpec,
    cx: F64,
    cy: F64,
    az_half: F64,
    az_mid: F64,
    rho_min: F64,
    rho_max: F64,
    z0: F64,
    z1: F64,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Ray indices (b * C + c) and primitive indices of all (ray, primitive) candidate pairs.

    A primitive can only be hit by rays inside its azimuth interval and elevation interval
    seen from the sensor, so each primitive gets a rectangle of the (beam, column) image.
    """
    ncol = spec.columns
    el = np.radians(spec.elevations_deg)
    order = np.argsort(el)
    el_sorted = el[order]
    dz1, dz0 = z1 - sensor[2], z0 - sensor[2]
    rmin = np.maximum(rho_min, 1e-3)
    el_hi = np.arctan2(dz1, np.where(dz1 > 0, rmin, rho_max))
    el_lo = np.arctan2(dz0, np.where(dz0 < 0, rmin, rho_max))
    b0 = np.searchsorted(el_sorted, el_lo - 1e-9, side="left")
    b1 = np.searchsorted(el_sorted, el_hi + 1e-9, side="right")
    step = 2 * np.pi / ncol
    rel = az_mid - yaw + np.pi
    c0 = np.ceil((rel - az_half) / step - 1e-9).astype(np.int64)
    c1 = np.floor((rel + az_half) / step + 1e-9).astype(np.int64)
    nb = np.maximum(b1 - b0, 0)
    nc = np.clip(c1 - c0 + 1, 0, ncol)
    keep = (rho_min < spec.max_range) & (nb > 0) & (nc > 0)
    k = np.nonzero(keep)[0]
    n = nb[k] * nc[k]
    total = int(n.sum())
    if total == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    prim = np.repeat(k, n)
    local = np.arange(total) - np.repeat(np.cumsum(n) - n, n)
    ncr = np.repeat(nc[k], n)
    beam = order[np.repeat(b0[k], n) + local // ncr]
    col = (np.repeat(c0[k], n) + local % ncr) % ncol
    return beam * ncol + col, prim


def _box_bounds(sensor: F64, boxes: F64) -> tuple[F64, F64, F64, F64]:
    """Azimuth half-width, mid azimuth, nearest and farthest planar distance of each box."""
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    hl, hw = boxes[:, 3] / 2, boxes[:, 4] / 2
    rx, ry = sensor[0] - boxes[:, 0], sensor[1] - boxes[:, 1]
    lx, ly = rx * c + ry * s, -rx * s + ry * c
    qx, qy = np.maximum(np.abs(lx) - hl, 0), np.maximum(np.abs(ly) - hw, 0)
    rho_min = np.hypot(qx, qy)
    sx = np.array([1, 1, -1, -1])[None] * hl[:, None]
    sy = np.array([1, -1, -1, 1])[None] * hw[:, None]
    px = boxes[:, :1] + c[:, None] * sx - s[:, None] * sy - sensor[0]
    py = boxes[:, 1:2] + s[:, None] * sx + c[:, None] * sy - sensor[1]
    mid = np.arctan2(-ry, -rx)
    rel = (np.arctan2(py, px) - mid[:, None] + np.pi) % (2 * np.pi) - np.pi
    lo, hi = rel.min(axis=1), rel.max(axis=1)
    inside = rho_min < 1e-6
    half = np.where(inside, np.pi, np.maximum(-lo, hi))
    return half, mid, rho_min, np.hypot(px, py).max(axis=1)


def _round_bounds(sensor: F64, cx: F64, cy: F64, r: F64) -> tuple[F64, F64, F64, F64]:
    d = np.hypot(cx - sensor[0], cy - sensor[1])
    half = np.where(d > r, np.arcsin(np.clip(r / np.maximum(d, _EPS), 0, 1)), np.pi)
    return half, np.arctan2(cy - sensor[1], cx - sensor[0]), np.maximum(d - r, 0), d + r


def _hit_boxes(
    o: F64, dirs: F64, boxes: F64, ray: NDArray[np.int64], k: NDArray[np.int64]
) -> tuple[F64, F64]:
    c, s = np.cos(boxes[k, 6]), np.sin(boxes[k, 6])
    d = dirs[ray]
    dxl = d[:, 0] * c + d[:, 1] * s
    dyl = -d[:, 0] * s + d[:, 1] * c
    dl = np.stack([dxl, dyl, d[:, 2]], axis=1)
    rx, ry = o[0] - boxes[k, 0], o[1] - boxes[k, 1]
    ol = np.stack([rx * c + ry * s, -rx * s + ry * c, o[2] - boxes[k, 2]], axis=1)
    h = boxes[k, 3:6] / 2
    safe = np.where(np.abs(dl) < 1e-12, 1e-12, dl)
    with np.errstate(over="ignore"):
        t1 = (-h - ol) / safe
        t2 = (h - ol) / safe
    tn = np.minimum(t1, t2)
    tmin = tn.max(axis=1)
    tmax = np.maximum(t1, t2).min(axis=1)
    hit = (tmax >= tmin) & (tmin > 1e-6)
    axis = tn.argmax(axis=1)
    cos = np.abs(dl[np.arange(len(k)), axis])
    return np.where(hit, tmin, np.inf), cos


def _hit_cylinders(
    o: F64, dirs: F64, cyl: F64, ray: NDArray[np.int64], k: NDArray[np.int64]
) -> tuple[F64, F64]:
    d = dirs[ray]
    ox, oy = o[0] - cyl[k, 0], o[1] - cyl[k, 1]
    r, z0, z1 = cyl[k, 2], cyl[k, 3], cyl[k, 4]
    a = np.maximum(d[:, 0] ** 2 + d[:, 1] ** 2, 1e-18)
    b = ox * d[:, 0] + oy * d[:, 1]
    cc = ox * ox + oy * oy - r * r
    disc = b * b - a * cc
    sq = np.sqrt(np.maximum(disc, 0))
    t = (-b - sq) / a
    z = o[2] + t * d[:, 2]
    side = (disc > 0) & (t > 1e-6) & (z >= z0) & (z <= z1)
    cos_side = np.abs((ox + t * d[:, 0]) * d[:, 0] + (oy + t * d[:, 1]) * d[:, 1]) / r
    with np.errstate(divide="ignore", invalid="ignore"):
        tc = (z1 - o[2]) / d[:, 2]
    px, py = ox + tc * d[:, 0], oy + tc * d[:, 1]
    cap = (d[:, 2] < 0) & (o[2] > z1) & (tc > 1e-6) & (px * px + py * py <= r * r)
    t_side = np.where(side, t, np.inf)
    t_cap = np.where(cap, tc, np.inf)
    use_cap = t_cap < t_side
    return np.where(use_cap, t_cap, t_side), np.where(use_cap, np.abs(d[:, 2]), cos_side)


def _hit_spheres(
    o: F64, dirs: F64, sph: F64, ray: NDArray[np.int64], k: NDArray[np.int64]
) -> tuple[F64, F64]:
    d = dirs[ray]
    oc = o[None] - sph[k, :3]
    r = sph[k, 3]
    b = (oc * d).sum(axis=1)
    cc = (oc * oc).sum(axis=1) - r * r
    disc = b * b - cc
    t = -b - np.sqrt(np.maximum(disc, 0))
    hit = (disc > 0) & (t > 1e-6)
    p = oc + t[:, None] * d
    cos = np.abs((p * d).sum(axis=1)) / r
    return np.where(hit, t, np.inf), cos


def raycast(
    sensor: F64,
    yaw: float,
    spec: LidarSpec,
    prims: Primitives,
    ground: GroundMap,
    *,
    exclude_owner: int = -1,
) -> RayHits:
    """Nearest hit of every ray of one sweep from `sensor` float64[3] (world) with heading yaw.

    The sensor is level (roll = pitch = 0); the ground is the plane z = 0.
    """
    dirs_s = spec.directions().reshape(-1, 3)
    c, s = np.cos(yaw), np.sin(yaw)
    dirs = np.stack(
        [c * dirs_s[:, 0] - s * dirs_s[:, 1], s * dirs_s[:, 0] + c * dirs_s[:, 1], dirs_s[:, 2]],
        axis=1,
    )
    nray = len(dirs)
    best = np.full(nray, np.inf)
    with np.errstate(divide="ignore"):
        tg = np.where(dirs[:, 2] < 0, -sensor[2] / dirs[:, 2], np.inf)
    best = np.minimum(best, tg)
    rays_l, t_l, cos_l, refl_l, own_l = [], [], [], [], []
    groups = (
        (prims.boxes, prims.box_refl, prims.box_owner, _hit_boxes, "box"),
        (prims.cylinders, prims.cyl_refl, prims.cyl_owner, _hit_cylinders, "cyl"),
        (prims.spheres, prims.sph_refl, prims.sph_owner, _hit_spheres, "sph"),
    )
    for arr, refl, owner, fn, kind in groups:
        if len(arr) == 0:
            continue
        if kind == "box":
            half, mid, rmin, rmax = _box_bounds(sensor, arr)
            z0, z1 = arr[:, 2] - arr[:, 5] / 2, arr[:, 2] + arr[:, 5] / 2
        elif kind == "cyl":
            half, mid, rmin, rmax = _round_bounds(sensor, arr[:, 0], arr[:, 1], arr[:, 2])
            z0, z1 = arr[:, 3], arr[:, 4]
        else:
            half, mid, rmin, rmax = _round_bounds(sensor, arr[:, 0], arr[:, 1], arr[:, 3])
            z0, z1 = arr[:, 2] - arr[:, 3], arr[:, 2] + arr[:, 3]
        rmin = np.where(owner == exclude_owner, np.inf, rmin) if exclude_owner >= 0 else rmin
        ray, k = _rects(sensor, yaw, spec, arr[:, 0], arr[:, 1], half, mid, rmin, rmax, z0, z1)
        if len(ray) == 0:
            continue
        t, cos = fn(sensor, dirs, arr, ray, k)
        hit = t < spec.max_range
        ray, k, t, cos = ray[hit], k[hit], t[hit], cos[hit]
        np.minimum.at(best, ray, t)
        rays_l.append(ray)
        t_l.append(t)
        cos_l.append(cos)
        refl_l.append(refl[k])
        own_l.append(owner[k])
    out_cos = np.abs(dirs[:, 2]).copy()
    out_refl = np.zeros(nray)
    out_own = np.full(nray, -1, np.int64)
    g = np.isfinite(best) & (best == tg)
    if g.any():
        p = sensor[None, :2] + best[g, None] * dirs[g, :2]
        out_refl[g] = REFLECTIVITY[ground.lookup(p)]
    if rays_l:
        ray = np.concatenate(rays_l)
        t = np.concatenate(t_l)
        win = t == best[ray]
        out_cos[ray[win]] = np.concatenate(cos_l)[win]
        out_refl[ray[win]] = np.concatenate(refl_l)[win]
        out_own[ray[win]] = np.concatenate(own_l)[win]
    best = np.where(best <= spec.max_range, best, np.inf)
    shape = (len(spec.elevations_deg), spec.columns)
    return RayHits(
        best.reshape(shape),
        out_cos.reshape(shape),
        out_refl.reshape(shape),
        out_own.reshape(shape),
    )


@dataclass(frozen=True)
class Scan:
    """Returned points of one sweep in the sensor frame: xyz float32[N, 3], intensity
    float32[N] in [0, 1], owner int64[N] (vehicle index or -1), beam / column int64[N]."""

    xyz: F32
    intensity: F32
    owner: NDArray[np.int64]
    beam: NDArray[np.int64]
    column: NDArray[np.int64]


def to_points(hits: RayHits, spec: LidarSpec, rng: np.random.Generator) -> Scan:
    """The returned points of a sweep under the spec's sensor model (module comment)."""
    if spec.carla is not None:
        return _carla_points(hits, spec, spec.carla, rng)
    return _material_points(hits, spec, rng)


def _scan(
    hits: RayHits,
    spec: LidarSpec,
    rays: tuple[NDArray[np.intp], NDArray[np.intp]],
    t: F64,
    intensity: F64,
) -> Scan:
    """The Scan of the rays (beams, columns) with returned ranges t and intensities."""
    b, c = rays
    d = spec.directions()[b, c]
    return Scan(
        (d * t[:, None]).astype(np.float32),
        intensity.astype(np.float32),
        hits.owner[b, c],
        b.astype(np.int64),
        c.astype(np.int64),
    )


def _carla_points(hits: RayHits, spec: LidarSpec, a: CarlaLidar, rng: np.random.Generator) -> Scan:
    """CARLA's ray-cast LiDAR: general drop-off of rays, intensity exp(-a d), range noise
    along the ray, intensity drop-off (RayCastLidar.cpp)."""
    cast = np.ones(hits.t.shape, bool)
    if a.dropoff_general_rate > np.finfo(np.float32).eps:
        cast = rng.random(hits.t.shape) >= a.dropoff_general_rate
    b, c = np.nonzero(cast & np.isfinite(hits.t) & (hits.t <= a.range))
    t = hits.t[b, c]
    inten = np.exp(-a.atmosphere_attenuation_rate * t)
    if a.noise_stddev > np.finfo(np.float32).eps:
        t = t + rng.normal(0.0, a.noise_stddev, len(t))
    alpha = a.dropoff_zero_intensity / a.dropoff_intensity_limit
    beta = 1.0 - a.dropoff_zero_intensity
    u = rng.random(len(t))
    keep = (inten > a.dropoff_intensity_limit) | (u < alpha * inten + beta)
    return _scan(hits, spec, (b[keep], c[keep]), t[keep], inten[keep])


def _material_points(hits: RayHits, spec: LidarSpec, rng: np.random.Generator) -> Scan:
    """Points with range noise, beam dropout and intensity = reflectivity x cos(incidence).

    Intensity also fades slowly with range and carries multiplicative and additive noise;
    dropout grows with range and for weak returns.
    """
    valid = np.isfinite(hits.t) & (hits.t >= spec.min_range)
    b, c = np.nonzero(valid)
    t = hits.t[b, c]
    inten = hits.refl[b, c] * hits.cos[b, c] * np.exp(-0.002 * t)
    inten = inten * (1 + rng.normal(0, 0.1, len(t))) + rng.normal(0, 0.015, len(t))
    inten = np.clip(inten, 0.0, 1.0)
    p_drop = spec.dropout + 0.06 * (t / spec.max_range) ** 2 + 0.25 * (inten < 0.03)
    keep = rng.random(len(t)) >= p_drop
    b, c, t, inten = b[keep], c[keep], t[keep], inten[keep]
    t = t + rng.normal(0, spec.range_sigma, len(t))
    return _scan(hits, spec, (b, c), t, inten)
