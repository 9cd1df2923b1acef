"""LiDAR ray casting against a slow per-ray reference, occlusion, patterns and intensity."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gevbev_core.data.synth.lidar import CarlaLidar, LidarSpec, RayHits, Scan, raycast, to_points
from gevbev_core.data.synth.scene import GRASS, ROAD, GroundMap, PrimitiveBuilder, Primitives
from gevbev_core.data.types import GridSpec, PointCloud
from gevbev_core.errors import ConfigError


def _flat_ground(material: int = ROAD) -> GroundMap:
    g = GridSpec.centered(150.0, 1.0)
    return GroundMap(g, np.full((g.height, g.width), material, np.uint8))


def _scene() -> Primitives:
    rng = np.random.default_rng(7)
    pb = PrimitiveBuilder()
    for _ in range(25):
        x, y, z0, length = rng.uniform(-40, 40), rng.uniform(-40, 40), rng.uniform(0, 1), 12.0
        pb.box(x, y, z0, rng.uniform(0.3, length), rng.uniform(0.1, 8), rng.uniform(0.2, 15),
               rng.uniform(-3, 3), 0.5, owner=1)  # fmt: skip
    for _ in range(10):
        pb.cylinder(rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(0.1, 1.0), 0.0,
                    rng.uniform(0.5, 8.0), 0.6, owner=2)  # fmt: skip
    for _ in range(10):
        pb.sphere(rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(1, 5),
                  rng.uniform(0.5, 3.0), 0.4, owner=3)  # fmt: skip
    pb.cylinder(3.0, 0.5, 0.6, 0.0, 1.2, 0.6, owner=4)  # below the sensor: top cap visible
    return pb.build()


def _ref_ray(o: np.ndarray, d: np.ndarray, p: Primitives, max_range: float) -> float:
    """Nearest hit distance by brute force over every primitive (scalar maths)."""
    best = -o[2] / d[2] if d[2] < 0 else math.inf
    for cx, cy, cz, ln, w, h, yaw in p.boxes:
        c, s = math.cos(yaw), math.sin(yaw)
        rx, ry = o[0] - cx, o[1] - cy
        ol = (rx * c + ry * s, -rx * s + ry * c, o[2] - cz)
        dl = (d[0] * c + d[1] * s, -d[0] * s + d[1] * c, d[2])
        lo, hi = -math.inf, math.inf
        for a in range(3):
            half = (ln, w, h)[a] / 2
            if abs(dl[a]) < 1e-12:
                if abs(ol[a]) > half:
                    lo, hi = 1.0, 0.0
                continue
            t1, t2 = (-half - ol[a]) / dl[a], (half - ol[a]) / dl[a]
            lo, hi = max(lo, min(t1, t2)), min(hi, max(t1, t2))
        if hi >= lo > 1e-6:
            best = min(best, lo)
    for cx, cy, r, z0, z1 in p.cylinders:
        ox, oy = o[0] - cx, o[1] - cy
        a = d[0] ** 2 + d[1] ** 2
        b = ox * d[0] + oy * d[1]
        disc = b * b - a * (ox * ox + oy * oy - r * r)
        if disc > 0 and a > 0:
            t = (-b - math.sqrt(disc)) / a
            if t > 1e-6 and z0 <= o[2] + t * d[2] <= z1:
                best = min(best, t)
        if d[2] < 0 and o[2] > z1:
            t = (z1 - o[2]) / d[2]
            if (ox + t * d[0]) ** 2 + (oy + t * d[1]) ** 2 <= r * r:
                best = min(best, t)
    for cx, cy, cz, r in p.spheres:
        oc = (o[0] - cx, o[1] - cy, o[2] - cz)
        b = sum(oc[i] * d[i] for i in range(3))
        disc = b * b - (sum(v * v for v in oc) - r * r)
        if disc > 0:
            t = -b - math.sqrt(disc)
            if t > 1e-6:
                best = min(best, t)
    return best if best <= max_range else math.inf


def test_raycast_matches_brute_force_reference() -> None:
    spec = LidarSpec(np.linspace(15, -30, 24), columns=720)
    prims = _scene()
    sensor, yaw = np.array([1.0, -2.0, 1.9]), 0.4
    hits = raycast(sensor, yaw, spec, prims, _flat_ground())
    dirs = spec.directions()
    c, s = math.cos(yaw), math.sin(yaw)
    rng = np.random.default_rng(0)
    checked = finite = 0
    for b, col in zip(rng.integers(0, 24, 900), rng.integers(0, 720, 900), strict=True):
        ds = dirs[b, col]
        d = np.array([c * ds[0] - s * ds[1], s * ds[0] + c * ds[1], ds[2]])
        ref = _ref_ray(sensor, d, prims, spec.max_range)
        got = hits.t[b, col]
        assert (math.isinf(ref) and math.isinf(got)) or abs(ref - got) < 1e-9, (b, col, ref, got)
        checked += 1
        finite += math.isfinite(ref) and ref < -sensor[2] / min(d[2], -1e-9)
    assert checked == 900 and finite > 100  # many rays really hit primitives before the ground


def test_ray_straight_down_hits_ground_at_mount_height() -> None:
    spec = LidarSpec(np.array([-90.0]), columns=8, range_sigma=0.0)
    hits = raycast(np.array([5.0, 3.0, 1.9]), 0.0, spec, Primitives(), _flat_ground())
    np.testing.assert_allclose(hits.t, 1.9, atol=1e-12)
    np.testing.assert_allclose(hits.cos, 1.0, atol=1e-12)


def test_near_box_occludes_far_box() -> None:
    pb = PrimitiveBuilder()
    pb.box(10.0, 0.0, 0.0, 2.0, 4.0, 3.0, 0.0, 0.5, owner=0)
    pb.box(20.0, 0.0, 0.0, 2.0, 2.0, 3.0, 0.0, 0.5, owner=1)
    spec = LidarSpec(np.linspace(5, -5, 11), columns=360)
    hits = raycast(np.array([0.0, 0.0, 1.5]), 0.0, spec, pb.build(), _flat_ground())
    front = hits.owner[:, 175:186]  # azimuths -5..+5 deg
    assert (front == 0).all() and not (hits.owner == 1).any()
    np.testing.assert_allclose(hits.t[5, 180], 9.0, atol=1e-9)  # level beam, face at x = 9
    # Without the near box, the far one is seen.
    pb2 = PrimitiveBuilder()
    pb2.box(20.0, 0.0, 0.0, 2.0, 2.0, 3.0, 0.0, 0.5, owner=1)
    hits2 = raycast(np.array([0.0, 0.0, 1.5]), 0.0, spec, pb2.build(), _flat_ground())
    assert (hits2.owner[5, 178:183] == 1).all()


def test_excluded_owner_is_transparent() -> None:
    pb = PrimitiveBuilder()
    pb.box(0.0, 0.0, 0.0, 4.5, 1.9, 1.5, 0.0, 0.5, owner=3)
    spec = LidarSpec.beams(32)
    hits = raycast(np.array([0.0, 0.0, 1.9]), 0.0, spec, pb.build(), _flat_ground(),
                   exclude_owner=3)  # fmt: skip
    assert not (hits.owner == 3).any()


def test_beam_patterns_and_columns() -> None:
    s64, s32 = LidarSpec.beams(64), LidarSpec.beams(32)
    e64 = s64.elevations_deg
    assert len(e64) == 64 and e64.max() == 2.0 and abs(e64.min() + 24.8) < 1e-9
    gaps = -np.diff(e64)
    assert gaps[:31].max() < gaps[32:].min()  # denser upper block, HDL-64E style
    assert len(s32.elevations_deg) == 32
    np.testing.assert_allclose(s32.elevations_deg[[0, -1]], [10.67, -30.67])
    d = s64.directions()
    assert d.shape == (64, 1800, 3)
    az = np.degrees(np.arctan2(d[0, :, 1], d[0, :, 0]))
    np.testing.assert_allclose(np.diff(np.unwrap(np.radians(az))), math.radians(0.2), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(d, axis=2), 1.0, atol=1e-12)


def test_intensity_range_and_materials() -> None:
    spec = LidarSpec.beams(64)
    rng = np.random.default_rng(1)
    grass = to_points(raycast(np.array([0, 0, 1.9]), 0, spec, Primitives(), _flat_ground(GRASS)),
                      spec, rng)  # fmt: skip
    road = to_points(raycast(np.array([0, 0, 1.9]), 0, spec, Primitives(), _flat_ground(ROAD)),
                     spec, rng)  # fmt: skip
    for sc in (grass, road):
        assert sc.intensity.min() >= 0.0 and sc.intensity.max() <= 1.0
        PointCloud(sc.xyz, sc.intensity, "lidar")  # types and shapes are valid
        # Points lie on the ground (z = -1.9 in the sensor frame) up to range noise.
        assert np.abs(sc.xyz[:, 2] + 1.9).max() < 0.15
    near = lambda sc: sc.intensity[np.linalg.norm(sc.xyz[:, :2], axis=1) < 15].mean()  # noqa: E731
    assert near(grass) > near(road) * 1.2  # asphalt is darker than grass, but overlaps
    # Cosine law: steeper incidence (near) returns brighter than grazing (far).
    r = np.linalg.norm(road.xyz[:, :2], axis=1)
    assert road.intensity[r < 8].mean() > 2 * road.intensity[(r > 40) & (r < 60)].mean()


# ------------------------------------------------------------------ CARLA's ray-cast LiDAR


def _half_grass_half_road() -> GroundMap:
    g = GridSpec.centered(300.0, 1.0)
    m = np.full((g.height, g.width), ROAD, np.uint8)
    m[:, : g.width // 2] = GRASS  # x < 0: grass, x >= 0: road
    return GroundMap(g, m)


def _carla_scan(spec: LidarSpec, ground: GroundMap, seed: int = 0) -> tuple[RayHits, Scan]:
    hits = raycast(np.array([0.0, 0.0, 1.9]), 0.0, spec, Primitives(), ground)
    return hits, to_points(hits, spec, np.random.default_rng(seed))


def test_carla_beam_layout_matches_its_attributes() -> None:
    spec = LidarSpec.beams(64, "carla")
    a = spec.carla
    assert a is not None and a == CarlaLidar()  # OPV2V's recorded sensor
    # CARLA: lasers evenly from upper_fov down to lower_fov; round(pps * dt / channels) rays
    # per laser and tick over the full 360 deg at rotation_frequency * delta_seconds = 1.
    np.testing.assert_allclose(spec.elevations_deg, 2.0 - np.arange(64) * 27.0 / 63, atol=1e-12)
    assert spec.columns == 1016 == round(1_300_000 * 0.05 / 64)
    assert spec.max_range == 120.0
    d = spec.directions()
    az = np.unwrap(np.arctan2(d[10, :, 1], d[10, :, 0]))
    np.testing.assert_allclose(np.diff(az), 2 * np.pi / 1016, atol=1e-12)
    s32 = LidarSpec.beams(32, "carla")
    assert s32.carla is not None and s32.carla.points_per_second == 650_240
    np.testing.assert_allclose(s32.elevations_deg[[0, -1]], [10.67, -30.67], atol=1e-12)
    assert s32.columns == spec.columns and len(s32.elevations_deg) == 32
    # Every returned point lies on its laser's ray (the range noise is along the ray).
    _, scan = _carla_scan(spec, _half_grass_half_road())
    el = np.degrees(np.arctan2(scan.xyz[:, 2], np.hypot(scan.xyz[:, 0], scan.xyz[:, 1])))
    np.testing.assert_allclose(el, spec.elevations_deg[scan.beam], atol=1e-3)


def test_carla_intensity_is_a_function_of_distance_only() -> None:
    spec = LidarSpec.beams(64, "carla")
    hits, scan = _carla_scan(spec, _half_grass_half_road())
    t = hits.t[scan.beam, scan.column]  # true distance of each returned point
    np.testing.assert_allclose(scan.intensity, np.exp(-0.004 * t), rtol=1e-6)
    r = np.linalg.norm(scan.xyz, axis=1)
    np.testing.assert_allclose(r - t, 0.0, atol=5 * 0.02 + 1e-4)  # noise_stddev 0.02
    assert abs(float(np.std(r - t)) - 0.02) < 0.001
    # The same distance on grass and on road gives the same intensities.
    grass, road = scan.xyz[:, 0] < 0, scan.xyz[:, 0] > 0
    _, sm = _carla_scan(_material_like(spec), _half_grass_half_road())
    tm = np.linalg.norm(sm.xyz, axis=1)
    for lo, hi in ((3, 6), (6, 10), (10, 20), (20, 40)):
        band = (t >= lo) & (t < hi)
        assert (band & grass).sum() > 200 and (band & road).sum() > 200
        ig, ir = scan.intensity[band & grass], scan.intensity[band & road]
        assert abs(np.median(ig) - np.median(ir)) < 2e-3, (lo, hi)
        assert abs(ig.mean() - ir.mean()) < 2e-3, (lo, hi)
        # The material model at the same places does tell grass from road.
        bm = (tm >= lo) & (tm < hi)
        mg, mr = sm.intensity[bm & (sm.xyz[:, 0] < 0)], sm.intensity[bm & (sm.xyz[:, 0] > 0)]
        assert mg.mean() > 1.3 * mr.mean(), (lo, hi)  # reflectivity 0.34 vs 0.20


def _material_like(spec: LidarSpec) -> LidarSpec:
    """The material model on the CARLA sensor's ray layout."""
    return LidarSpec(spec.elevations_deg, columns=spec.columns, max_range=spec.max_range)


def test_carla_general_dropoff_drops_its_rate_of_rays() -> None:
    spec = LidarSpec.beams(64, "carla")
    hits, scan = _carla_scan(spec, _half_grass_half_road(), seed=3)
    # Ground hits nearer than 89 m have intensity > dropoff_intensity_limit 0.7: only the
    # general drop-off (rate 0.1, before the ray is cast) removes them.
    near = np.isfinite(hits.t) & (hits.t < 85.0)
    returned = np.zeros(hits.t.shape, bool)
    returned[scan.beam, scan.column] = True
    n = int(near.sum())
    kept = returned[near].mean()
    assert n > 30_000
    assert abs(kept - 0.9) < 4 * np.sqrt(0.09 / n), kept
    assert not returned[~np.isfinite(hits.t)].any()  # no hit, no point (sky, beyond range)


def test_carla_intensity_dropoff_follows_the_documented_rule() -> None:
    # Strong drop-off parameters and lasers looking just below the horizon, so that hits from
    # 27 m to beyond range carry intensities on both sides of the limit.
    a = CarlaLidar(
        upper_fov=-1.0,
        lower_fov=-4.0,
        dropoff_general_rate=0.0,
        dropoff_intensity_limit=0.9,
        dropoff_zero_intensity=0.8,
    )
    spec = LidarSpec.from_carla(a)
    hits, scan = _carla_scan(spec, _half_grass_half_road(), seed=5)
    returned = np.zeros(hits.t.shape, bool)
    returned[scan.beam, scan.column] = True
    inten = np.exp(-0.004 * hits.t)
    hit = np.isfinite(hits.t)
    assert returned[hit & (inten > 0.9)].all()  # above the limit: always kept
    p_keep = 0.8 / 0.9 * inten + (1 - 0.8)  # alpha I + beta
    for lo, hi in ((0.62, 0.7), (0.7, 0.8), (0.8, 0.9)):
        band = hit & (inten > lo) & (inten <= hi)
        n = int(band.sum())
        want = float(p_keep[band].mean())
        assert n > 2000, (lo, hi)
        assert abs(returned[band].mean() - want) < 4 * np.sqrt(want * (1 - want) / n), (lo, hi)


def test_carla_attributes_are_checked() -> None:
    with pytest.raises(ConfigError, match="360"):
        CarlaLidar(rotation_frequency=10.0)
    with pytest.raises(ConfigError, match="dropoff"):
        CarlaLidar(dropoff_intensity_limit=0.0)
    with pytest.raises(ConfigError, match="model"):
        LidarSpec.beams(64, "solid")  # type: ignore[arg-type]
