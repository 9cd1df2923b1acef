"""Multi-CAV sample assembly: ego-frame points, GT union, ego removal, noise, box queries."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gevbev_core.boxes import points_in_boxes
from gevbev_core.data.sample import (
    CropRange,
    Sample,
    bev_box_query,
    build_sample,
    count_points_in_boxes,
    ego_only,
)
from gevbev_core.data.types import (
    BevRaster,
    Boxes3D,
    CavFrame,
    GridSpec,
    PointCloud,
    ScenarioFrame,
    lidar_frame_id,
)
from gevbev_core.errors import ConfigError

LIDAR_Z = 1.9


# ------------------------------------------------------------------- helpers (also used elsewhere)


def pose(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    t = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:3, 3] = (x, y, z)
    return t


def make_cav(
    cav_id: str,
    lidar_pose: np.ndarray,
    xyz: np.ndarray,
    *,
    boxes: np.ndarray | None = None,
    ids: list[int] | None = None,
    road: np.ndarray | None = None,
) -> CavFrame:
    """A CAV frame: points xyz in its sensor frame, boxes [N, 7] in "map"."""
    fid = lidar_frame_id(cav_id)
    xyz = np.asarray(xyz, np.float32).reshape(-1, 3)
    inten = np.linspace(0.1, 0.9, len(xyz)).astype(np.float32)
    b = np.zeros((0, 7)) if boxes is None else np.asarray(boxes, np.float64).reshape(-1, 7)
    i = np.arange(len(b), dtype=np.int64) if ids is None else np.asarray(ids, np.int64)
    ego = lidar_pose @ pose(0, 0, -LIDAR_Z, 0)
    raster = None
    if road is not None:
        raster = BevRaster(road, GridSpec.centered(50.0, 0.2), fid)
    return CavFrame(
        cav_id=cav_id,
        frame_index=70,
        stamp_ns=0,
        lidar_pose=lidar_pose,
        points=PointCloud(xyz, inten, fid),
        objects=Boxes3D(b, "map", i),
        true_ego_pose=ego,
        noisy_ego_pose=ego,
        ego_speed=0.0,
        road=raster,
    )


def ground_ring(rng: np.random.Generator, n: int, r_max: float = 40.0) -> np.ndarray:
    """Points float32[n, 3] in a sensor frame: ground hits (z = -LIDAR_Z) and some above."""
    r = rng.uniform(2.0, r_max, n)
    a = rng.uniform(-np.pi, np.pi, n)
    z = np.where(rng.random(n) < 0.7, -LIDAR_Z + rng.normal(0, 0.02, n), rng.uniform(-1, 1, n))
    return np.stack([r * np.cos(a), r * np.sin(a), z], axis=1).astype(np.float32)


def box_in_map(x: float, y: float, yaw: float) -> list[float]:
    return [x, y, 0.8, 4.4, 2.0, 1.6, yaw]


def three_cav_frame(seed: int = 0, n: int = 3000) -> ScenarioFrame:
    """Ego at (10, 5) heading 30 deg; CAV b 20 m ahead, heading -60 deg; CAV c 70 m away.

    Objects: the ego's own box (seen by b), a car seen by all (id 7), one per CAV.
    """
    rng = np.random.default_rng(seed)
    pe = pose(10, 5, LIDAR_Z, math.radians(30))
    pb = pe @ pose(20, 3, 0, math.radians(-90))
    pc = pose(80, 5, LIDAR_Z, 0.0)
    own = box_in_map(10.3, 5.2, math.radians(30))  # the ego's vehicle: 0.36 m off its pose
    shared = box_in_map(*(pe @ [8, -4, 0, 1])[:2], 0.4)
    boxes_e = [shared, box_in_map(*(pe @ [-12, 6, 0, 1])[:2], 1.0)]
    boxes_b = [own, shared, box_in_map(*(pe @ [30, 10, 0, 1])[:2], -2.0)]
    boxes_c = [box_in_map(55, 5, 0.0), box_in_map(*(pe @ [200, 0, 0, 1])[:2], 0.0)]
    road = np.zeros((500, 500), bool)
    road[200:300, :] = True
    cavs = (
        make_cav("100", pe, ground_ring(rng, n), boxes=boxes_e, ids=[7, 11], road=road),
        make_cav("205", pb, ground_ring(rng, n), boxes=boxes_b, ids=[1, 7, 12]),
        make_cav("99x", pc, ground_ring(rng, n), boxes=boxes_c, ids=[13, 14]),
    )
    return ScenarioFrame("scn", 70, 0, cavs)


# ------------------------------------------------------------------------------ slow references


def slow_inside_bev(p: np.ndarray, box: np.ndarray) -> bool:
    """Point in rotated rectangle via the signs of the edge cross products of its corners."""
    c, s = math.cos(box[6]), math.sin(box[6])
    hl, hw = box[3] / 2, box[4] / 2
    corners = [
        (box[0] + c * u - s * v, box[1] + s * u + c * v)
        for u, v in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))
    ]
    for k in range(4):
        (x0, y0), (x1, y1) = corners[k], corners[(k + 1) % 4]
        if (x1 - x0) * (p[1] - y0) - (y1 - y0) * (p[0] - x0) < -1e-9:
            return False
    return True


def slow_distance_bev(p: np.ndarray, box: np.ndarray) -> float:
    """0 inside, else the distance to the nearest of the four edge segments."""
    if slow_inside_bev(p, box):
        return 0.0
    c, s = math.cos(box[6]), math.sin(box[6])
    hl, hw = box[3] / 2, box[4] / 2
    corners = [
        np.array([box[0] + c * u - s * v, box[1] + s * u + c * v])
        for u, v in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))
    ]
    best = math.inf
    for k in range(4):
        a, b = corners[k], corners[(k + 1) % 4]
        t = min(1.0, max(0.0, float(np.dot(p - a, b - a) / np.dot(b - a, b - a))))
        best = min(best, float(np.linalg.norm(p - (a + t * (b - a)))))
    return best


def slow_count(xyz: np.ndarray, boxes: np.ndarray) -> list[int]:
    out = []
    for box in boxes:
        n = 0
        for p in xyz:
            if slow_inside_bev(p, box) and abs(p[2] - box[2]) <= box[5] / 2 + 1e-9:
                n += 1
        out.append(n)
    return out


# ----------------------------------------------------------------------------------------- tests


def test_points_are_moved_into_the_ego_frame_and_cropped() -> None:
    frame = three_cav_frame()
    s = build_sample(frame)
    assert s.cav_ids == ("100", "205", "99x")
    assert s.frame_id == lidar_frame_id("100")
    assert s.points.dtype == np.float32 and s.cav_index.dtype == np.int64
    ego_inv = np.linalg.inv(frame.ego.lidar_pose)
    crop = CropRange()
    for k, cav in enumerate(frame.cavs):
        expected = []
        t = ego_inv @ cav.lidar_pose
        for p, i in zip(cav.points.xyz, cav.points.intensity, strict=True):
            q = t @ np.array([p[0], p[1], p[2], 1.0])
            if -50 <= q[0] < 50 and -50 <= q[1] < 50 and -3 <= q[2] < 3:
                expected.append((*q[:3], i))
        got = np.concatenate(
            [s.points[s.cav_index == k], s.intensity[s.cav_index == k, None]], axis=1
        )
        np.testing.assert_allclose(got, np.array(expected).reshape(-1, 4), atol=1e-4)
        np.testing.assert_allclose(s.t_ego_from_cav[k], t, atol=1e-12)
        np.testing.assert_allclose(s.origins[k], t[:3, 3], atol=1e-12)
    assert crop.contains(s.points).all()
    assert (s.cav_index == 2).sum() > 0  # CAV c is 70 m away: only its near side is kept


def test_gt_is_the_deduplicated_union_without_the_ego_vehicle() -> None:
    frame = three_cav_frame()
    s = build_sample(frame)
    # ids: ego sees 7, 11; b sees 1 (the ego itself), 7, 12; c sees 13 and 14 (200 m out)
    assert sorted(s.boxes.ids.tolist()) == [7, 11, 12, 13]
    ego_inv = np.linalg.inv(frame.ego.lidar_pose)
    for cav in frame.cavs:
        for box, i in zip(cav.objects.data, cav.objects.ids, strict=True):
            if i not in s.boxes.ids:
                continue
            got = s.boxes.data[s.boxes.ids == i][0]
            c = ego_inv @ np.array([box[0], box[1], box[2], 1.0])
            np.testing.assert_allclose(got[:3], c[:3], atol=1e-9)
            np.testing.assert_allclose(got[3:6], box[3:6])
            d = (got[6] - (box[6] - math.radians(30)) + math.pi) % (2 * math.pi) - math.pi
            assert abs(d) < 1e-9
    assert s.boxes.frame_id == s.frame_id


def test_ego_box_is_kept_when_it_is_farther_than_the_match_radius() -> None:
    s = build_sample(three_cav_frame(), ego_match_radius=0.3)  # the ego's box is 0.36 m off
    assert 1 in s.boxes.ids.tolist()


def test_box_point_counts_match_a_slow_count() -> None:
    frame = three_cav_frame(seed=1, n=400)
    # put points inside the shared box (id 7) so that the counts are not all zero
    pe = frame.ego.lidar_pose
    rng = np.random.default_rng(5)
    inside = np.column_stack(
        [rng.uniform(6.5, 9.5, 50), rng.uniform(-4.8, -3.2, 50), rng.uniform(-1.8, -0.4, 50)]
    )
    ego = make_cav(
        "100",
        pe,
        np.concatenate([frame.ego.points.xyz, inside]),
        boxes=frame.ego.objects.data,
        ids=[7, 11],
    )
    frame = ScenarioFrame("scn", 70, 0, (ego, *frame.cavs[1:]))
    s = build_sample(frame)
    assert s.box_num_points.tolist() == slow_count(s.points, s.boxes.data)
    assert s.box_num_points.max() > 3
    np.testing.assert_array_equal(
        s.box_num_points, points_in_boxes(s.points, s.boxes.data).sum(axis=0)
    )
    np.testing.assert_array_equal(s.trainable_boxes(), s.box_num_points > 3)


def test_ego_only_options() -> None:
    frame = three_cav_frame()
    one = build_sample(frame, cavs=1)
    assert one.cav_ids == ("100",) and (one.cav_index == 0).all()
    assert sorted(one.boxes.ids.tolist()) == [7, 11]  # only the ego's own object list
    full = build_sample(frame)
    view = ego_only(full)
    np.testing.assert_array_equal(view.points, one.points)
    assert view.num_cavs == 1 and view.t_ego_from_cav.shape == (1, 4, 4)
    assert sorted(view.boxes.ids.tolist()) == sorted(full.boxes.ids.tolist())
    assert view.box_num_points.tolist() == slow_count(view.points, view.boxes.data)
    near = build_sample(frame, com_range=45.0)
    assert near.cav_ids == ("100", "205")  # CAV c is 70 m from the ego
    with pytest.raises(ConfigError):
        build_sample(frame, cavs=0)


def test_localization_noise_moves_only_cooperative_points() -> None:
    frame = three_cav_frame()
    clean = build_sample(frame)
    noisy = build_sample(frame, loc_noise=(0.5, 1.0), rng=np.random.default_rng(3))
    again = build_sample(frame, loc_noise=(0.5, 1.0), rng=np.random.default_rng(3))
    np.testing.assert_array_equal(noisy.points, again.points)
    np.testing.assert_array_equal(
        noisy.points[noisy.cav_index == 0], clean.points[clean.cav_index == 0]
    )
    np.testing.assert_array_equal(noisy.boxes.data, clean.boxes.data)
    assert not np.allclose(noisy.t_ego_from_cav[1], clean.t_ego_from_cav[1])
    # rotation noise alone turns a CAV about its own sensor: origin fixed, ranges kept
    rot = build_sample(frame, loc_noise=(0.0, 1.0), rng=np.random.default_rng(4))
    np.testing.assert_allclose(rot.origins, clean.origins, atol=1e-9)
    t_rel = rot.t_ego_from_cav[1] @ np.linalg.inv(clean.t_ego_from_cav[1])
    assert abs(t_rel[2, 2] - 1) < 1e-12 and 0 < abs(math.atan2(t_rel[1, 0], t_rel[0, 0])) < 0.1
    # translation noise alone shifts a CAV's points by one constant vector
    tr = build_sample(frame, loc_noise=(0.3, 0.0), rng=np.random.default_rng(4))
    src = frame.cavs[1].points.xyz.astype(np.float64)
    a = src @ tr.t_ego_from_cav[1][:3, :3].T + tr.t_ego_from_cav[1][:3, 3]
    b = src @ clean.t_ego_from_cav[1][:3, :3].T + clean.t_ego_from_cav[1][:3, 3]
    shift = a - b
    np.testing.assert_allclose(shift, np.broadcast_to(shift[0], shift.shape), atol=1e-9)
    assert shift[0, 2] == pytest.approx(0.0, abs=1e-9) and np.linalg.norm(shift[0]) > 0
    with pytest.raises(ConfigError):
        build_sample(frame, loc_noise=(0.1, 0.0))


def test_empty_clouds_and_no_objects() -> None:
    pe = pose(0, 0, LIDAR_Z, 0)
    other = make_cav("2", pose(5, 0, LIDAR_Z, 0), np.zeros((0, 3)))
    frame = ScenarioFrame("e", 1, 0, (make_cav("1", pe, np.zeros((0, 3))), other))
    s = build_sample(frame)
    assert len(s) == 0 and len(s.boxes) == 0 and s.box_num_points.shape == (0,)
    assert s.num_cavs == 2 and ego_only(s).num_cavs == 1
    assert count_points_in_boxes(np.zeros((0, 3)), np.zeros((2, 7))).tolist() == [0, 0]
    inside, dist = bev_box_query(np.zeros((3, 2)), np.zeros((0, 7)), 4.0)
    assert inside.tolist() == [-1] * 3 and np.isinf(dist).all()


def test_sample_validates_shapes() -> None:
    s = build_sample(three_cav_frame(n=100))
    with pytest.raises(ValueError, match="cav_index"):
        Sample(**{**s.__dict__, "cav_index": s.cav_index[:-1]})
    with pytest.raises(ValueError, match="road_valid"):
        Sample(**{**s.__dict__, "road_valid": np.ones((3, 3), bool)})
    with pytest.raises(ConfigError):
        CropRange(x=(1.0, 1.0))


def test_bev_box_query_matches_slow_distances() -> None:
    rng = np.random.default_rng(11)
    boxes = np.array(
        [
            [0, 0, 0, 4.4, 2.0, 1.6, 0.3],
            [6, 1, 0, 4.0, 1.8, 1.5, -1.2],
            [-8, -5, 0, 10.0, 2.5, 3.0, 2.9],
        ]
    )
    xy = rng.uniform(-20, 20, (3000, 2))
    inside, dist = bev_box_query(xy, boxes, 4.0)
    for p, i, d in zip(xy, inside, dist, strict=True):
        ds = [slow_distance_bev(p, b) for b in boxes]
        best = min(ds)
        if best <= 4.0 - 1e-9:
            assert d == pytest.approx(best, abs=1e-9)
        elif best > 4.0 + 1e-9:
            assert np.isinf(d)
        holders = [k for k, b in enumerate(boxes) if slow_inside_bev(p, b)]
        assert (i in holders) if holders else i == -1
    assert (inside >= 0).sum() > 20 and np.isfinite(dist).sum() > 200


def test_count_points_in_boxes_matches_the_dense_op() -> None:
    rng = np.random.default_rng(2)
    xyz = rng.uniform([-30, -30, -3], [30, 30, 3], (20000, 3))
    boxes = np.column_stack(
        [
            rng.uniform(-30, 30, (40, 2)),
            rng.uniform(-1, 1, 40),
            rng.uniform(2, 12, 40),
            rng.uniform(1.5, 3, 40),
            rng.uniform(1, 3, 40),
            rng.uniform(-4, 4, 40),
        ]
    )
    got = count_points_in_boxes(xyz, boxes)
    np.testing.assert_array_equal(got, points_in_boxes(xyz, boxes).sum(axis=0))
    assert got.sum() > 100


@pytest.fixture(scope="module")
def synth_frame() -> ScenarioFrame:
    from gevbev_core.data.synth.generate import make_scenario, render_frame

    sc = make_scenario(3, frames=1, cavs=3, beams=32)
    return ScenarioFrame(sc.name, 0, 0, render_frame(sc, 0))


def test_synthetic_frame_cooperative_cavs_are_gt_boxes_and_the_ego_is_not(
    synth_frame: ScenarioFrame,
) -> None:
    s = build_sample(synth_frame)
    assert s.num_cavs == 3 and len(s.boxes) > 3
    inside, _ = bev_box_query(s.origins[:, :2], s.boxes.data, 0.0)
    # the ego's own vehicle was removed; each cooperative CAV (seen by the others) is a GT box
    # around its own sensor, with the CAV's id (the synthetic world numbers CAVs like vehicles)
    assert inside[0] == -1 and int(s.cav_ids[0]) not in s.boxes.ids.tolist()
    for k in (1, 2):
        assert inside[k] >= 0 and s.boxes.ids[inside[k]] == int(s.cav_ids[k])
        assert s.box_num_points[inside[k]] > 3
    assert s.box_num_points.tolist() == points_in_boxes(s.points, s.boxes.data).sum(0).tolist()
    # the ego's road raster comes along unchanged, in the ego frame
    assert s.road is synth_frame.ego.road and s.road is not None
    ground = s.points[(s.cav_index == 0) & (s.points[:, 2] < -1.7)]
    on_road, _ = s.road.grid.cell_of(ground[:, :2].astype(np.float64))
    assert 0.2 < s.road.mask.ravel()[on_road[on_road >= 0]].mean() < 1.0
