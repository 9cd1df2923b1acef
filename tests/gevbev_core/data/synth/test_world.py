"""Town geometry vs rasters, traffic consistency, CAV choice and per-frame CAV content."""

from __future__ import annotations

import math

import numpy as np
from shapely.geometry import Polygon

from gevbev_core.data.synth import BEV_GRID, LIDAR_HEIGHT, SynthScenario, hd_map
from gevbev_core.data.synth.raster import vehicle_raster
from gevbev_core.data.synth.scene import ROAD, SIDEWALK
from gevbev_core.data.synth.traffic import DT
from gevbev_core.data.types import LABEL_CAR, CavFrame


def test_lane_centrelines_are_road_and_buildings_are_not(scenario: SynthScenario) -> None:
    town = scenario.town
    pts = []
    for s in town.streets:
        for d in (-1, 1):
            for k in range(s.lanes):
                for t in np.linspace(s.a + 15, s.b - 15, 9):
                    pts.append(s.point(float(t), s.lane_offset(d, k)))
    assert town.is_road(np.asarray(pts)).all()
    b = town.static.boxes
    buildings = b[(b[:, 5] > 4.0) & (b[:, 3] > 6) & (b[:, 4] > 6)]
    assert len(buildings) > 5
    assert not town.is_road(buildings[:, :2]).any()
    # Just beyond the curb of every street lies the raised sidewalk, which is not road.
    side = []
    for s in town.streets:
        cross = sorted([s.a, s.b, *(n.xy[s.axis] for n in town.nodes if s.index in n.streets)])
        gap = int(np.argmax(np.diff(cross)))
        mid = 0.5 * (cross[gap] + cross[gap + 1])  # between two junctions
        side += [s.point(mid, s.half_width(1) + 0.6), s.point(mid, -s.half_width(-1) - 0.6)]
    assert (town.ground.lookup(np.asarray(side)) == SIDEWALK).all()
    counts = np.bincount(town.ground.material.ravel(), minlength=5)
    assert 0.1 < counts[ROAD] / counts.sum() < 0.6


def test_town_has_the_promised_structures(scenario: SynthScenario) -> None:
    town = scenario.town
    kinds = {n.kind for n in town.nodes}
    assert kinds == {"x", "t"}
    assert {s.lanes for s in town.streets} - {0}
    assert town.ring_radius > 20  # curved ring corners
    assert len(town.static.cylinders) > 50 and len(town.static.spheres) > 20  # poles, trees
    hd = hd_map(town)
    assert hd.frame_id == "map" and hd.grid.resolution == 0.2
    c = hd.grid.cell_centers()[::997]
    agree = town.is_road(c) == hd.mask.reshape(-1)[::997]
    assert agree.mean() > 0.98  # only boundary cells may differ between 0.1 m and 0.2 m


def test_vehicles_never_overlap_and_move_smoothly(scenario: SynthScenario) -> None:
    tr = scenario.traffic
    st = tr.states
    for f in range(0, len(st), 3):
        polys = []
        for (x, y, yaw, _), (length, w, _) in zip(st[f], tr.sizes, strict=True):
            c, s = math.cos(yaw), math.sin(yaw)
            corners = [(x + c * a - s * b, y + s * a + c * b)
                       for a, b in ((length / 2, w / 2), (length / 2, -w / 2),
                                    (-length / 2, -w / 2), (-length / 2, w / 2))]  # fmt: skip
            polys.append(Polygon(corners))
        for i in range(len(polys)):
            for j in range(i + 1, len(polys)):
                if abs(st[f, i, 0] - st[f, j, 0]) < 15 and abs(st[f, i, 1] - st[f, j, 1]) < 15:
                    assert polys[i].intersection(polys[j]).area < 1e-9, (f, i, j)
    drive = tr.driving
    v = st[:, drive, 3]
    assert v.min() >= 0 and v.max() < 20 and v.mean() > 2.0
    assert np.abs(np.diff(v, axis=0)).max() <= 8.0 * 2 * DT + 1e-9  # |a| <= 8 m/s^2
    step = np.linalg.norm(np.diff(st[:, drive, :2], axis=0), axis=2)
    mean_v = 0.5 * (v[1:] + v[:-1])
    assert np.abs(step - mean_v * 2 * DT).max() < 0.1  # positions follow the speeds
    dyaw = np.abs((np.diff(st[:, drive, 2], axis=0) + np.pi) % (2 * np.pi) - np.pi)
    assert dyaw.max() < 0.25  # no heading jumps at 10 Hz
    parked = st[:, ~drive]
    assert (parked == parked[:1]).all()


def test_cavs_are_driving_cars_within_range(scenario: SynthScenario) -> None:
    tr = scenario.traffic
    cav = list(tr.cavs)
    assert len(cav) == 3 and tr.driving[cav].all() and (tr.labels[cav] == LABEL_CAR).all()
    assert 45 <= tr.comm_range <= 70
    d = np.linalg.norm(tr.states[:, cav, :2] - tr.states[:, cav[:1], :2], axis=2)
    assert d.max() < tr.comm_range
    ids = [str(i) for i in tr.ids[cav]]
    assert ids == sorted(ids) and len(set(tr.ids.tolist())) == len(tr.ids)


def test_frame_contents(scenario: SynthScenario, frame0: tuple[CavFrame, ...]) -> None:
    tr = scenario.traffic
    st = tr.states[0]
    assert [f.cav_id for f in frame0] == scenario.cav_ids()
    for j, f in enumerate(frame0):
        vi = tr.cavs[j]
        rays = scenario.lidar.columns * len(scenario.lidar.elevations_deg)
        assert 0.7 * rays <= len(f.points) <= 0.9 * rays  # sky; CARLA's general drop-off 0.1
        np.testing.assert_allclose(f.lidar_pose[:3, 3], [st[vi, 0], st[vi, 1], LIDAR_HEIGHT])
        np.testing.assert_allclose(f.true_ego_pose[:2, 3], st[vi, :2])
        gnss = np.linalg.norm(f.noisy_ego_pose[:2, 3] - f.true_ego_pose[:2, 3])
        assert gnss < 2.0
        assert f.ego_speed == st[vi, 3]
        assert int(f.cav_id) not in f.objects.ids.tolist()
        # Every vehicle box holding a point is in the objects, and nothing else.
        world = f.points.xyz.astype(np.float64) @ f.lidar_pose[:3, :3].T + f.lidar_pose[:3, 3]
        inside_any = set()
        for i, ((x, y, yaw, _), (length, w, h)) in enumerate(zip(st, tr.sizes, strict=True)):
            if i == vi:
                continue
            c, s = math.cos(yaw), math.sin(yaw)
            lx = (world[:, 0] - x) * c + (world[:, 1] - y) * s
            ly = -(world[:, 0] - x) * s + (world[:, 1] - y) * c
            m = (np.abs(lx) < length / 2 + 0.1) & (np.abs(ly) < w / 2 + 0.1)
            m &= (world[:, 2] > 0.3) & (world[:, 2] < h + 0.1)  # not the ground below it
            if m.sum() >= 3:
                inside_any.add(int(tr.ids[i]))
        seen = set(f.objects.ids.tolist())
        assert inside_any <= seen
        assert len(seen) >= 3
        # Other CAVs are vehicles too: each CAV nearby is either seen or simply occluded.
        assert f.road is not None and f.vehicles is not None
        assert f.road.grid == BEV_GRID and f.road.frame_id == f.points.frame_id
        # The cell under the CAV itself is road; its own box is not in the vehicle raster.
        centre = BEV_GRID.cell_of(np.array([[0.0, 0.0]]))[0][0]
        assert f.road.mask.reshape(-1)[centre]
        assert not f.vehicles.mask.reshape(-1)[centre]
        assert f.vehicles.mask.any()
        labels = dict(zip(f.objects.ids.tolist(), f.objects.labels.tolist(), strict=True))
        for i in np.nonzero(np.isin(tr.ids, f.objects.ids))[0]:
            assert labels[int(tr.ids[i])] == tr.labels[i]


def test_vehicle_raster_matches_cell_loop() -> None:
    from gevbev_core.data.types import GridSpec

    grid = GridSpec(0.5, 24, 20, -6.0, -5.0)
    boxes = np.array([[1.0, 0.5, 4.5, 1.9, 0.3], [-3.0, -2.0, 2.0, 1.0, -1.2],
                      [20.0, 0.0, 4.0, 2.0, 0.0]])  # fmt: skip
    c, s = math.cos(0.7), math.sin(0.7)
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:2, 3] = [10.0, -4.0]
    world = boxes.copy()
    world[:, :2] = boxes[:, :2] @ pose[:2, :2].T + pose[:2, 3]
    world[:, 4] += 0.7
    got = vehicle_raster(world, grid, pose, "s").mask
    ref = np.zeros_like(got)
    for r in range(grid.height):
        for col in range(grid.width):
            px = grid.origin_x + (col + 0.5) * grid.resolution
            py = grid.origin_y + (r + 0.5) * grid.resolution
            for x, y, length, w, yaw in boxes:
                lx = (px - x) * math.cos(yaw) + (py - y) * math.sin(yaw)
                ly = -(px - x) * math.sin(yaw) + (py - y) * math.cos(yaw)
                if abs(lx) <= length / 2 and abs(ly) <= w / 2:
                    ref[r, col] = True
    assert ref.sum() > 20
    np.testing.assert_array_equal(got, ref)
    assert not vehicle_raster(world[:0], grid, pose, "s").mask.any()


def test_corridor_gaps_cull_changes_nothing(scenario: SynthScenario) -> None:
    from gevbev_core.data.synth.traffic import LOOK_N, LOOK_STEP, corridor_gaps

    # Vehicles of a real frame, each with a curved corridor ahead, against every-pair testing.
    rng = np.random.default_rng(0)
    st = scenario.traffic.states[0, scenario.traffic.driving]
    sizes = scenario.traffic.sizes[scenario.traffic.driving]
    pos, yaw, v = st[:, :2], st[:, 2], st[:, 3]
    hl, hw = sizes[:, 0] / 2, sizes[:, 1] / 2
    look = np.arange(LOOK_N, dtype=np.float64) * LOOK_STEP
    bend = rng.uniform(-0.02, 0.02, len(pos))[:, None] * look[None]  # heading change along it
    head = yaw[:, None] + bend
    step = np.stack([np.cos(head), np.sin(head)], axis=2) * LOOK_STEP
    start = pos + hl[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
    pts = start[:, None] + np.cumsum(step, axis=1) - step[:, :1]
    fast = corridor_gaps(pts, pos, yaw, v, hl, hw, look)
    slow = corridor_gaps(pts, pos, yaw, v, hl, hw, look, cull=False)
    np.testing.assert_array_equal(fast[0], slow[0])
    np.testing.assert_array_equal(fast[1], slow[1])
    assert np.isfinite(fast[0]).sum() >= 3  # some vehicles do follow another
