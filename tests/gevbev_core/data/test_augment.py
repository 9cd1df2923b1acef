"""Free-space points against a per-ray loop; geometric augmentation keeps points, boxes, rasters
and sensor origins consistent."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gevbev_core.data.augment import (
    FreeSpaceConfig,
    GeometricConfig,
    GeometricTransform,
    add_free_space,
    affine_points,
    augment_geometric,
    free_space_points,
    voxel_downsample,
)
from gevbev_core.data.sample import build_sample, count_points_in_boxes
from gevbev_core.data.types import BevRaster, GridSpec, ScenarioFrame
from gevbev_core.errors import ConfigError
from tests.gevbev_core.data.test_sample import (
    LIDAR_Z,
    ground_ring,
    make_cav,
    pose,
    slow_inside_bev,
    three_cav_frame,
)

# ------------------------------------------------------------------------------------ free space


OPV2V_DISTANCES = (1.5, 3.0, 4.5, 6.0, 7.5)  # the paper: a 1.5 m step up to 7.5 m


def slow_free_space(
    xyz: np.ndarray, height: float = -1.5, distances: tuple[float, ...] = OPV2V_DISTANCES
) -> list[tuple[float, float, float]]:
    """Every candidate point, ray by ray, before the voxel down-sampling."""
    out = []
    for x, y, z in np.asarray(xyz, np.float64):
        if z >= height:
            continue
        d = math.hypot(x, y)
        for delta in distances:
            if d <= delta:
                continue
            f = (d - delta) / d
            if z * f < height:
                out.append((x * f, y * f, z * f))
    return out


def voxel_keys(p: np.ndarray, size: float) -> set[tuple[int, int, int]]:
    return {tuple(int(v) for v in k) for k in np.floor(np.asarray(p, np.float64) / size)}


def test_free_space_distances() -> None:
    np.testing.assert_allclose(FreeSpaceConfig().distances(), [1.5, 3, 4.5, 6, 7.5])
    np.testing.assert_allclose(FreeSpaceConfig.v2v4real().distances(), np.arange(1, 7) * 1.5)
    public = FreeSpaceConfig(start=1.0, distance=8.5)  # the public code's arange(1, 9, 1.5)
    np.testing.assert_allclose(public.distances(), [1, 2.5, 4, 5.5, 7, 8.5])
    for bad in ({"step": 0.0}, {"start": 9.0}, {"voxel": -1.0}):
        with pytest.raises(ConfigError):
            FreeSpaceConfig(**bad)


def test_free_space_points_match_a_per_ray_loop() -> None:
    rng = np.random.default_rng(0)
    xyz = ground_ring(rng, 1500, r_max=30.0)
    # near the sensor, right below it, not ground, deep below (a ramp): rays of every kind
    xyz[:6] = [[0.5, 0, -1.8], [1, 0, -1.6], [0, 0, -1.8], [20, 0, -1.0], [3, 4, -3], [0, 25, -3]]
    cfg = FreeSpaceConfig()
    got = free_space_points(xyz, cfg)
    ref = np.array(slow_free_space(xyz))
    assert got.dtype == np.float32 and len(got) > 100
    # one point per occupied voxel, the voxels are exactly those of the candidates ...
    assert len(voxel_keys(got, 0.4)) == len(got)
    assert voxel_keys(got, 0.4) == voxel_keys(ref, 0.4)
    # ... and every kept point is one of the candidates
    d = np.abs(got[:, None, :] - ref[None, :, :]).max(axis=2).min(axis=1)
    assert d.max() < 1e-4
    assert (got[:, 2] < cfg.height).all()
    assert len(free_space_points(np.zeros((0, 3)), cfg)) == 0


def test_voxel_downsample_dense_and_sorted_paths_agree() -> None:
    rng = np.random.default_rng(1)
    p = rng.uniform(-5, 5, (5000, 3))
    small = voxel_downsample(p, 0.4)
    assert voxel_keys(p[small], 0.4) == voxel_keys(p, 0.4) and len(small) == len(set(small))
    far = np.concatenate([p, [[1e7, -1e7, 1e7]]])  # a span too large for the dense table
    big = voxel_downsample(far, 0.4)
    assert voxel_keys(far[big], 0.4) == voxel_keys(far, 0.4)
    assert len(big) == len(voxel_keys(far, 0.4))
    assert len(voxel_downsample(np.zeros((0, 2)), 0.4)) == 0


def test_build_sample_free_space_lies_on_each_cavs_rays() -> None:
    frame = three_cav_frame(n=800)
    s = build_sample(frame, free_space=FreeSpaceConfig())
    fs = s.is_free_space
    assert fs.sum() > 100 and (s.intensity[fs] == -1).all()
    for k, cav in enumerate(frame.cavs):
        mine = s.points[fs & (s.cav_index == k)].astype(np.float64)
        assert len(mine) > 0
        t_inv = np.linalg.inv(s.t_ego_from_cav[k])
        local = mine @ t_inv[:3, :3].T + t_inv[:3, 3]
        assert (local[:, 2] < -1.5).all()
        ref = np.array(slow_free_space(cav.points.xyz))
        d = np.abs(local[:, None, :] - ref[None, :, :]).max(axis=2).min(axis=1)
        assert d.max() < 1e-3


def test_add_free_space_on_a_sample_matches_build_time_free_space() -> None:
    rng = np.random.default_rng(4)
    pe = pose(3, -2, LIDAR_Z, 0.7)
    frame = ScenarioFrame("f", 1, 0, (make_cav("1", pe, ground_ring(rng, 2000, r_max=35)),))
    built = build_sample(frame, free_space=FreeSpaceConfig())
    added = add_free_space(build_sample(frame))
    for s in (built, added):
        assert s.is_free_space.sum() > 0
    np.testing.assert_array_equal(
        np.sort(built.points[built.is_free_space], axis=0),
        np.sort(added.points[added.is_free_space], axis=0),
    )
    with pytest.raises(ConfigError, match="already has free-space"):
        add_free_space(built)


# ------------------------------------------------------------------------------------- geometric


def test_transform_matrix_and_point_mapping_agree() -> None:
    tf = GeometricTransform(0.7, True, False, 1.03, np.array([0.1, -0.2, 0.05]))
    c, s = math.cos(0.7), math.sin(0.7)
    expected = np.array(
        [
            [-1.03 * c, 1.03 * s, 0, 0.1],
            [1.03 * s, 1.03 * c, 0, -0.2],
            [0, 0, 1.03, 0.05],
            [0, 0, 0, 1],
        ]
    )
    np.testing.assert_allclose(tf.matrix, expected, atol=1e-12)
    rng = np.random.default_rng(0)
    p = rng.normal(0, 20, (50, 3))
    slow = np.array([(expected @ np.append(q, 1.0))[:3] for q in p])
    np.testing.assert_allclose(tf.apply_points(p), slow, atol=1e-9)
    np.testing.assert_allclose(tf.apply_xy(p[:, :2]), slow[:, :2], atol=1e-9)
    np.testing.assert_allclose(affine_points(np.linalg.inv(expected), slow), p, atol=1e-9)


@pytest.mark.parametrize(
    ("fx", "fy"), [(False, False), (True, False), (False, True), (True, True)]
)
def test_flips_change_yaw_handedness(fx: bool, fy: bool) -> None:
    theta = 0.4
    tf = GeometricTransform(theta, fx, fy, 1.0, np.zeros(3))
    yaw = np.linspace(-3, 3, 13)
    r = yaw + theta
    expected = {
        (False, False): r,
        (True, False): math.pi - r,
        (False, True): -r,
        (True, True): r + math.pi,
    }[(fx, fy)]
    d = (tf.apply_yaw(yaw) - expected + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(d, 0, atol=1e-12)


def box_corners(b: np.ndarray) -> np.ndarray:
    c, s = math.cos(b[6]), math.sin(b[6])
    return np.array(
        [
            [b[0] + c * u - s * v, b[1] + s * u + c * v]
            for u in (-b[3] / 2, b[3] / 2)
            for v in (-b[4] / 2, b[4] / 2)
        ]
    )


def test_moved_box_corners_are_the_moved_corners() -> None:
    frame = three_cav_frame(n=200)
    s = build_sample(frame)
    for seed in range(8):
        tf = GeometricTransform.sample(np.random.default_rng(seed))
        moved = tf.apply_boxes(s.boxes)
        for b0, b1 in zip(s.boxes.data, moved.data, strict=True):
            a = np.sort(np.round(tf.apply_xy(box_corners(b0)), 9), axis=0)
            b = np.sort(np.round(box_corners(b1), 9), axis=0)
            np.testing.assert_allclose(a, b, atol=1e-7)
            assert b1[5] == pytest.approx(b0[5] * tf.scale)


def test_augmentation_is_consistent_and_deterministic() -> None:
    frame = three_cav_frame(n=2000)
    s = build_sample(frame, free_space=FreeSpaceConfig())
    # points inside the boxes (BEV) before the augmentation
    inside_before = [
        [slow_inside_bev(p, b) for b in s.boxes.data] for p in s.points[:, :2].astype(np.float64)
    ]
    cfg = GeometricConfig()
    a, tf = augment_geometric(s, np.random.default_rng(7), cfg)
    b, tf2 = augment_geometric(s, np.random.default_rng(7), cfg)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(tf.matrix, tf2.matrix)
    c, _ = augment_geometric(s, np.random.default_rng(8), cfg)
    assert not np.array_equal(a.points[:10], c.points[:10])

    moved = tf.apply_points(s.points.astype(np.float64))
    kept = s.crop.contains(moved)
    np.testing.assert_allclose(a.points, moved[kept], atol=1e-4)
    np.testing.assert_array_equal(a.cav_index, s.cav_index[kept])
    assert s.crop.contains(a.points).all()
    ids = {int(i): k for k, i in enumerate(a.boxes.ids)}
    for row, p_in in zip(np.flatnonzero(kept), np.array(inside_before)[kept], strict=True):
        for k0, was_in in enumerate(p_in):
            k1 = ids.get(int(s.boxes.ids[k0]))
            if k1 is None:
                continue
            box = a.boxes.data[k1]
            assert (
                slow_inside_bev(moved[row, :2], box) == was_in
                or abs(_edge_margin(moved[row, :2], box)) < 1e-6
            )
    # origins and t_ego_from_cav moved alike; the inverse still finds each CAV's sensor frame
    np.testing.assert_allclose(a.origins, tf.apply_points(s.origins), atol=1e-9)
    for k in range(a.num_cavs):
        back = affine_points(np.linalg.inv(a.t_ego_from_cav[k]), a.points[a.cav_index == k])
        orig = affine_points(np.linalg.inv(s.t_ego_from_cav[k]), s.points[s.cav_index == k])
        np.testing.assert_allclose(back, orig[kept[s.cav_index == k]], atol=1e-3)
    np.testing.assert_array_equal(
        a.box_num_points, count_points_in_boxes(a.points[~a.is_free_space], a.boxes.data)
    )


def _edge_margin(p: np.ndarray, box: np.ndarray) -> float:
    c, s = math.cos(box[6]), math.sin(box[6])
    u = c * (p[0] - box[0]) + s * (p[1] - box[1])
    v = -s * (p[0] - box[0]) + c * (p[1] - box[1])
    return min(box[3] / 2 - abs(u), box[4] / 2 - abs(v))


def test_road_cells_map_to_road_cells() -> None:
    grid = GridSpec.centered(50.0, 0.2)
    yy, xx = np.mgrid[0:500, 0:500]
    mask = ((xx - 250) ** 2 + (yy - 180) ** 2 < 90**2) | ((yy > 300) & (yy < 330))
    raster = BevRaster(mask, grid, "ego")
    interior = mask.copy()
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            interior &= np.roll(np.roll(mask, dr, 0), dc, 1)
    interior[[0, -1], :] = interior[:, [0, -1]] = False  # np.roll wraps around the border
    rows, cols = np.nonzero(interior)
    centres = np.stack(
        [grid.origin_x + (cols + 0.5) * 0.2, grid.origin_y + (rows + 0.5) * 0.2], axis=1
    )
    for seed in range(6):
        tf = GeometricTransform.sample(np.random.default_rng(seed))
        out, valid = tf.apply_raster(raster)
        q = tf.apply_xy(centres)
        cell, ok = grid.cell_of(q)
        assert ok.mean() > 0.9
        assert out.mask.ravel()[cell[ok]].all()
        assert valid.ravel()[cell[ok]].all()
        # a slow nearest-neighbour resample of a few cells
        inv = np.linalg.inv(tf.matrix)
        for r, c in np.random.default_rng(seed).integers(0, 500, (200, 2)):
            x, y = grid.origin_x + (c + 0.5) * 0.2, grid.origin_y + (r + 0.5) * 0.2
            px, py = (inv @ [x, y, 0, 1])[:2]
            sc, sr = math.floor((px + 50) / 0.2), math.floor((py + 50) / 0.2)
            src_ok = 0 <= sc < 500 and 0 <= sr < 500
            assert valid[r, c] == src_ok
            assert out.mask[r, c] == (src_ok and mask[sr, sc])
    ident, v = GeometricTransform().apply_raster(raster)
    np.testing.assert_array_equal(ident.mask, mask)
    assert v.all()
    _, v45 = GeometricTransform(math.pi / 4).apply_raster(raster, np.ones_like(mask))
    assert not v45[0, 0] and v45[250, 250]


def test_augmenting_a_sample_moves_its_rasters_and_valid_masks() -> None:
    s = build_sample(three_cav_frame(n=300))
    assert s.road is not None and s.road_valid is None
    a, tf = augment_geometric(s, np.random.default_rng(1))
    assert a.road is not None and a.road_valid is not None and a.vehicles is None
    expected, valid = tf.apply_raster(s.road)
    np.testing.assert_array_equal(a.road.mask, expected.mask)
    np.testing.assert_array_equal(a.road_valid, valid)
    twice, _ = augment_geometric(a, np.random.default_rng(2))
    assert twice.road_valid is not None and twice.road_valid.sum() <= a.road_valid.sum()


def test_point_noise_and_empty_samples() -> None:
    s = build_sample(three_cav_frame(n=300))
    quiet = GeometricConfig(
        max_rotation=0,
        flip_x=False,
        flip_y=False,
        scale_range=(1, 1),
        translation_sigma=0.0,
        point_noise_sigma=0.05,
    )
    a, tf = augment_geometric(s, np.random.default_rng(0), quiet)
    assert np.array_equal(tf.matrix, np.eye(4))
    err = a.points - s.points[s.crop.contains(s.points)]
    assert 0.03 < err.std() < 0.07
    pe = pose(0, 0, LIDAR_Z, 0)
    empty = build_sample(ScenarioFrame("e", 0, 0, (make_cav("1", pe, np.zeros((0, 3))),)))
    e, _ = augment_geometric(empty, np.random.default_rng(0))
    assert len(e) == 0 and len(e.boxes) == 0
    assert len(add_free_space(empty)) == 0
    with pytest.raises(ConfigError):
        GeometricConfig(scale_range=(1.1, 1.0))
