"""GT on the evaluation grid against per-cell loops: nearest raster cell, cells inside boxes."""

from __future__ import annotations

import numpy as np

from gevbev_core.data.types import BevRaster, GridSpec
from gevbev_core.eval.grids import eval_grid, object_gt, road_gt, sample_raster


def _nearest_reference(raster: BevRaster, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per point: the raster cell whose centre is nearest; among equally near cells the one
    farthest along +x, then +y (a point on an edge belongs to the +x / +y cell)."""
    g = raster.grid
    value = np.zeros(len(xy), bool)
    inside = np.zeros(len(xy), bool)
    x1, y1 = g.origin_x + g.width * g.resolution, g.origin_y + g.height * g.resolution
    for n, (x, y) in enumerate(xy):
        if not (g.origin_x <= x < x1 and g.origin_y <= y < y1):
            continue
        best, best_key = None, None
        for r in range(g.height):
            for c in range(g.width):
                cx = g.origin_x + (c + 0.5) * g.resolution
                cy = g.origin_y + (r + 0.5) * g.resolution
                d = round(float(np.hypot(x - cx, y - cy)), 9)
                key = (d, -c, -r)
                if best_key is None or key < best_key:
                    best, best_key = (r, c), key
        assert best is not None
        inside[n] = True
        value[n] = raster.mask[best]
    return value, inside


def test_sample_raster_is_the_nearest_cell_with_edges_to_plus_x_y():
    rng = np.random.default_rng(0)
    grid = GridSpec(0.2, 12, 10, -1.2, -1.0)
    raster = BevRaster(rng.random((10, 12)) < 0.5, grid, "ego")
    coarse = GridSpec(0.4, 8, 7, -1.6, -1.4).cell_centers()  # on raster corners, some outside
    pts = np.concatenate([coarse, rng.uniform(-1.5, 1.5, (200, 2))])
    got, inside = sample_raster(raster, pts)
    want, want_inside = _nearest_reference(raster, pts)
    np.testing.assert_array_equal(inside, want_inside)
    np.testing.assert_array_equal(got, want)
    assert inside.sum() > 100 and (~inside).sum() > 10


def test_road_gt_at_the_raster_resolution_is_the_raster():
    rng = np.random.default_rng(1)
    grid = eval_grid(0.2)
    raster = BevRaster(rng.random((grid.height, grid.width)) < 0.3, grid, "ego")
    gt, valid = road_gt(raster, eval_grid(0.2))
    assert valid.all()
    np.testing.assert_array_equal(gt, raster.mask.ravel())
    gt4, valid4 = road_gt(raster, eval_grid(0.4))
    assert gt4.shape == (250 * 250,) and valid4.all()
    # 0.4 m cell (r, c) samples raster cell (2r + 1, 2c + 1): its centre is that cell's corner.
    np.testing.assert_array_equal(gt4.reshape(250, 250), raster.mask[1::2, 1::2])


def test_road_gt_without_a_raster_evaluates_nothing():
    gt, valid = road_gt(None, eval_grid(0.4))
    assert gt.shape == valid.shape == (62500,)
    assert not gt.any() and not valid.any()


def test_object_gt_against_a_per_cell_loop():
    grid = GridSpec(0.4, 30, 25, -6.0, -5.0)
    boxes = np.array(
        [
            [0.0, 0.0, -1.0, 4.4, 2.0, 1.6, 0.3],
            [3.5, -2.0, -1.0, 4.0, 1.8, 1.5, -1.2],
            [-4.0, 3.0, -1.0, 6.0, 2.4, 2.0, np.pi / 2],
        ]
    )
    got = object_gt(boxes, grid)
    want = np.zeros(grid.num_cells, bool)
    for n, (x, y) in enumerate(grid.cell_centers()):
        for b in boxes:
            dx, dy = x - b[0], y - b[1]
            u = np.cos(b[6]) * dx + np.sin(b[6]) * dy
            v = -np.sin(b[6]) * dx + np.cos(b[6]) * dy
            want[n] |= abs(u) <= b[3] / 2 and abs(v) <= b[4] / 2
    np.testing.assert_array_equal(got, want)
    assert 50 < got.sum() < 300
    assert not object_gt(np.zeros((0, 7)), grid).any()
