"""Road and object targets against slow per-point references; caps, observability, empties."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gevbev_core.data.augment import GeometricTransform
from gevbev_core.data.sample import Sample, count_points_in_boxes
from gevbev_core.data.types import BevRaster, Boxes3D, GridSpec
from gevbev_core.errors import ConfigError
from gevbev_core.model.heads.targets import (
    IGNORE,
    ObjectTargetConfig,
    RoadTargetConfig,
    Targets,
    continuous_samples,
    object_targets,
    observed,
    raster_lookup,
    road_targets,
)
from tests.gevbev_core.data.test_sample import slow_distance_bev, slow_inside_bev

GRID = GridSpec.centered(50.0, 0.2)
BOXES = np.array(
    [
        [5.0, 3.0, -1.1, 4.4, 2.0, 1.6, 0.5],  # trainable: a cluster of points inside
        [-15.0, -8.0, -1.1, 4.0, 1.8, 1.5, -1.0],  # trainable
        [20.0, -20.0, -1.1, 4.4, 2.0, 1.6, 2.0],  # two points only: ignored
    ]
)


def road_mask() -> np.ndarray:
    yy, xx = np.mgrid[0:500, 0:500]
    return ((yy > 220) & (yy < 280)) | ((xx > 300) & (xx < 340))  # |y| < 6 m, x in 10..18


def make_sample(
    n: int = 4000,
    *,
    boxes: np.ndarray = BOXES,
    road: bool = True,
    seed: int = 0,
    road_valid: np.ndarray | None = None,
) -> Sample:
    rng = np.random.default_rng(seed)
    # scatter above the boxes' tops (-0.3 m): only the clusters below count as box points
    pts = [np.column_stack([rng.uniform(-45, 45, (n, 2)), rng.uniform(0.0, 1.0, n)])]
    for b, m in zip(boxes, (60, 40, 2), strict=False):
        u = rng.uniform(-0.45, 0.45, (m, 2)) * b[3:5]
        c, s = math.cos(b[6]), math.sin(b[6])
        xy = b[:2] + np.column_stack([c * u[:, 0] - s * u[:, 1], s * u[:, 0] + c * u[:, 1]])
        pts.append(np.column_stack([xy, np.full(m, b[2])]))
    xyz = np.concatenate(pts).astype(np.float32)
    if n == 0:
        xyz = np.zeros((0, 3), np.float32)
    inten = np.full(len(xyz), 0.5, np.float32)
    inten[: len(xyz) // 10] = -1.0  # some free-space points: never seeds
    real = inten >= 0
    bx = Boxes3D(boxes.reshape(-1, 7), "ego", np.arange(len(boxes), dtype=np.int64))
    raster = BevRaster(road_mask(), GRID, "ego") if road else None
    return Sample(
        scenario="t",
        frame_index=0,
        stamp_ns=0,
        frame_id="ego",
        cav_ids=("a",),
        t_ego_from_cav=np.eye(4)[None],
        points=xyz,
        intensity=inten,
        cav_index=np.zeros(len(xyz), np.int64),
        boxes=bx,
        box_num_points=count_points_in_boxes(xyz[real], bx.data),
        road=raster,
        road_valid=road_valid,
    )


def slow_cells(seeds: np.ndarray, grid: GridSpec, seed: int, offsets: int, sigma: float) -> set:
    """The cells continuous_samples marks, one point at a time, replaying its random draws."""
    rng = np.random.default_rng(seed)
    ox, oy, res = np.float32(grid.origin_x), np.float32(grid.origin_y), np.float32(grid.resolution)
    seeds = seeds.astype(np.float32)
    batches = [seeds] + [
        seeds + rng.standard_normal(seeds.shape, np.float32) * np.float32(sigma)
        for _ in range(offsets)
    ]
    cells = set()
    for batch in batches:
        for x, y in batch:
            c, r = math.floor((x - ox) / res), math.floor((y - oy) / res)
            if 0 <= c < grid.width and 0 <= r < grid.height:
                cells.add((r, c))
    return cells


def slow_label(raster: BevRaster, x: float, y: float) -> bool | None:
    g = raster.grid
    c, r = math.floor((x - g.origin_x) / g.resolution), math.floor((y - g.origin_y) / g.resolution)
    if not (0 <= c < g.width and 0 <= r < g.height):
        return None
    return bool(raster.mask[r, c])


# ----------------------------------------------------------------------------- building blocks


def test_continuous_samples_one_per_marked_cell() -> None:
    rng = np.random.default_rng(3)
    seeds = rng.uniform(-20, 20, (300, 2))
    grid = GridSpec(0.4, 100, 80, -20.0, -16.0)
    xy = continuous_samples(seeds, grid, np.random.default_rng(9), offsets=4, sigma=3.0)
    cell, inside = grid.cell_of(xy)
    assert inside.all()
    expected = slow_cells(seeds, grid, 9, 4, 3.0)
    assert {divmod(int(k), grid.width) for k in cell} == expected
    assert len(set(cell.tolist())) == len(xy)  # no two samples in one cell
    # continuous: positions spread inside their cells, not at the centres
    frac = (xy - [grid.origin_x, grid.origin_y]) / 0.4 % 1.0
    assert frac.std() > 0.2 and frac.min() > 0 and frac.max() < 1
    gauss = continuous_samples(
        seeds, grid, np.random.default_rng(9), offsets=4, sigma=3.0, jitter_sigma=1.0
    )
    assert len(gauss) == len(xy) and np.abs(gauss - xy).max() > 0.4
    none = continuous_samples(np.zeros((0, 2)), grid, np.random.default_rng(0), offsets=3, sigma=3)
    assert none.shape == (0, 2)


def test_raster_lookup_and_observed_match_slow_loops() -> None:
    raster = BevRaster(road_mask(), GRID, "ego")
    rng = np.random.default_rng(1)
    xy = rng.uniform(-60, 60, (3000, 2))
    valid = np.ones((500, 500), bool)
    valid[:, :100] = False
    value, known = raster_lookup(raster, xy, valid)
    for p, v, k in zip(xy, value, known, strict=True):
        ref = slow_label(raster, *p)
        in_valid = (
            ref is not None and valid[math.floor((p[1] + 50) / 0.2), math.floor((p[0] + 50) / 0.2)]
        )
        assert k == bool(in_valid)
        if ref is not None:
            assert v == ref
    centres = rng.uniform(-30, 30, (400, 2))
    obs = observed(xy, centres, 2.0)
    brute = (np.linalg.norm(xy[:, None] - centres[None], axis=2) < 2.0).any(axis=1)
    np.testing.assert_array_equal(obs, brute)
    assert 0 < obs.sum() < len(xy)
    assert observed(xy, np.zeros((0, 2))).sum() == 0 and len(observed(np.zeros((0, 2)), xy)) == 0


# -------------------------------------------------------------------------------------------- road


def test_road_labels_agree_with_the_raster_and_caps_hold() -> None:
    s = make_sample()
    t = road_targets(s, np.random.default_rng(0))
    assert isinstance(t, Targets) and t.xy.dtype == np.float32 and t.labels.dtype == np.int8
    assert t.num_positive == 3000 and t.num_negative == 3000 and t.num_ignored == 0
    assert s.road is not None
    for (x, y), lab in zip(t.xy.astype(np.float64), t.labels, strict=True):
        assert slow_label(s.road, x, y) == bool(lab)
    # no two targets share a 0.4 m cell
    cells = np.floor((t.xy.astype(np.float64) + 50) / 0.4).astype(int)
    assert len({tuple(c) for c in cells}) == len(t)
    # with large caps everything labelled is kept: compare with the replayed candidates
    big = RoadTargetConfig(max_positive=10**6, max_negative=10**6)
    everything = road_targets(s, np.random.default_rng(0), big)
    seeds = s.points[s.intensity >= 0, :2]
    n_cells = len(slow_cells(seeds, GridSpec(0.4, 250, 250, -50.0, -50.0), 0, 10, 3.0))
    assert len(everything) == n_cells
    small = road_targets(
        s, np.random.default_rng(0), RoadTargetConfig(max_positive=7, max_negative=5)
    )
    assert small.num_positive == 7 and small.num_negative == 5
    full = {tuple(p) for p in everything.xy.tolist()}
    assert all(tuple(p) in full for p in small.xy.tolist())


def test_road_targets_respect_valid_cells_and_centres() -> None:
    valid = np.ones((500, 500), bool)
    valid[:, 250:] = False  # x >= 0 unknown
    s = make_sample(road_valid=valid)
    t = road_targets(s, np.random.default_rng(1))
    assert len(t) > 0 and (t.xy[:, 0] < 0).all()
    centres = np.random.default_rng(2).uniform(-40, 0, (300, 2))
    tc = road_targets(s, np.random.default_rng(1), centres_xy=centres, nu=2.0)
    d = np.linalg.norm(tc.xy[:, None].astype(np.float64) - centres[None], axis=2).min(axis=1)
    assert (d < 2.0).all()
    assert tc.num_negative == 3000  # observability is applied before the caps


def test_road_determinism_and_empty_cases() -> None:
    s = make_sample()
    a = road_targets(s, np.random.default_rng(5))
    b = road_targets(s, np.random.default_rng(5))
    c = road_targets(s, np.random.default_rng(6))
    np.testing.assert_array_equal(a.xy, b.xy)
    np.testing.assert_array_equal(a.labels, b.labels)
    assert not np.array_equal(a.xy, c.xy)
    assert (
        len(road_targets(make_sample(n=0, boxes=np.zeros((0, 7))), np.random.default_rng(0))) == 0
    )
    with pytest.raises(ConfigError, match="no road raster"):
        road_targets(make_sample(road=False), np.random.default_rng(0))
    with pytest.raises(ConfigError):
        RoadTargetConfig(voxel=0.0)


# ----------------------------------------------------------------------------------------- objects


def slow_object_label(p: np.ndarray, gt: np.ndarray, ignored: np.ndarray, margin: float) -> tuple:
    """(label, near) by the rule of the module notes, one box at a time."""
    if any(slow_inside_bev(p, b) for b in gt):
        return 1, True
    if any(slow_inside_bev(p, b) for b in ignored):
        return IGNORE, False
    near = any(slow_distance_bev(p, b) < margin for b in gt)
    return 0, near


def test_object_labels_agree_with_the_boxes() -> None:
    s = make_sample()
    assert s.trainable_boxes().tolist() == [True, True, False]
    gt, ign = BOXES[:2], BOXES[2:]
    t = object_targets(s, np.random.default_rng(0))
    assert t.num_positive > 50 and t.num_negative > 100
    n_far = 0
    for p, lab in zip(t.xy.astype(np.float64), t.labels, strict=True):
        ref, near = slow_object_label(p, gt, ign, 4.0)
        assert lab == ref
        n_far += ref == 0 and not near
    assert n_far == 50 * 2  # the background cap: 50 per trainable box
    # every near target is kept: the uncapped run (same random draws) has the same near set
    uncapped = object_targets(
        s, np.random.default_rng(0), ObjectTargetConfig(background_per_box=10**6)
    )

    def near_set(tt: Targets) -> set:
        return {
            tuple(p)
            for p in tt.xy.astype(np.float64).tolist()
            if slow_object_label(np.array(p), gt, ign, 4.0)[1]
        }

    assert near_set(uncapped) == near_set(t) and len(uncapped) > len(t)
    # box samples cover the boxes densely
    assert sum(slow_inside_bev(p, BOXES[1]) for p in t.xy.astype(np.float64)) >= 2 * 4.0 * 1.8


def test_object_ignored_band_option_and_ignored_boxes() -> None:
    s = make_sample(seed=1)
    t = object_targets(s, np.random.default_rng(1), ObjectTargetConfig(near_label=IGNORE))
    gt, ign = BOXES[:2], BOXES[2:]
    for p, lab in zip(t.xy.astype(np.float64), t.labels, strict=True):
        ref, near = slow_object_label(p, gt, ign, 4.0)
        if ref == 1:
            assert lab == 1
        elif near:
            assert lab == IGNORE
        else:
            assert lab == ref
    # a box with <= 3 points: targets inside it are ignored, none are positive
    inside_ign = [slow_inside_bev(p, BOXES[2]) for p in t.xy.astype(np.float64)]
    assert all(lab == IGNORE for lab, i in zip(t.labels, inside_ign, strict=True) if i)
    with pytest.raises(ConfigError):
        ObjectTargetConfig(near_label=2)


def test_object_targets_with_centres_determinism_and_empties() -> None:
    s = make_sample(seed=2)
    centres = np.random.default_rng(3).uniform(-45, 45, (2000, 2))
    t = object_targets(s, np.random.default_rng(4), centres_xy=centres)
    d = np.linalg.norm(t.xy[:, None].astype(np.float64) - centres[None], axis=2).min(axis=1)
    assert (d < 2.0).all() and len(t) > 0
    again = object_targets(s, np.random.default_rng(4), centres_xy=centres)
    np.testing.assert_array_equal(t.xy, again.xy)
    no_boxes = make_sample(boxes=np.zeros((0, 7)))
    assert len(object_targets(no_boxes, np.random.default_rng(0))) == 0  # 50 * 0 background
    nothing = make_sample(n=0, boxes=np.zeros((0, 7)))
    assert len(object_targets(nothing, np.random.default_rng(0))) == 0
    # boxes without points are ignored areas: nothing to train on
    empty_pts = Sample(**{**make_sample(n=0).__dict__, "box_num_points": np.zeros(3, np.int64)})
    e = object_targets(empty_pts, np.random.default_rng(0))
    assert len(e) == 0


def test_targets_follow_a_geometric_transform() -> None:
    s = make_sample()
    t = road_targets(s, np.random.default_rng(0))
    tf = GeometricTransform(0.3, True, False, 1.02, np.array([0.1, 0.2, 0.0]))
    assert s.road is not None
    moved, _ = tf.apply_raster(s.road)
    xy = tf.apply_xy(t.xy.astype(np.float64))
    value, known = raster_lookup(moved, xy)
    agree = value[known] == t.labels[known].astype(bool)
    assert agree.mean() > 0.97  # labels differ only within a cell of the road edges
    with pytest.raises(ValueError, match="int8"):
        Targets(t.xy, t.labels.astype(np.int64), "ego")
