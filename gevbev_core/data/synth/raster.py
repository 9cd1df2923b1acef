"""BEV ground-truth rasters (road surface, vehicles) sampled at the cells of a sensor grid."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from gevbev_core.data.synth.town import Town
from gevbev_core.data.types import F64, BevRaster, GridSpec


def cell_centers_world(grid: GridSpec, pose: F64) -> F64:
    """Float64[H*W, 2] world xy of the grid's cell centres (grid in the frame of 4x4 `pose`)."""
    xy = grid.cell_centers()
    return np.asarray(xy @ pose[:2, :2].T + pose[:2, 3], np.float64)


def road_raster(town: Town, grid: GridSpec, pose: F64, frame_id: str) -> BevRaster:
    """Road surface (lanes, parking strips, junctions; not sidewalks) at the cell centres."""
    m = town.is_road(cell_centers_world(grid, pose)).reshape(grid.height, grid.width)
    return BevRaster(m, grid, frame_id)


def vehicle_raster(boxes: F64, grid: GridSpec, pose: F64, frame_id: str) -> BevRaster:
    """Cells whose centre lies inside any of the world BEV boxes [N, 5] (x, y, l, w, yaw).

    Each box is tested only against the cells of its bounding rectangle in the grid.
    """
    mask = np.zeros(grid.num_cells, bool)
    if len(boxes):
        inv = np.linalg.inv(pose)
        ctr = boxes[:, :2] @ inv[:2, :2].T + inv[:2, 3]
        yaw = boxes[:, 4] + np.arctan2(inv[1, 0], inv[0, 0])
        r = 0.5 * np.hypot(boxes[:, 2], boxes[:, 3])
        res = grid.resolution
        c0 = np.floor((ctr[:, 0] - r - grid.origin_x) / res).astype(np.int64)
        c1 = np.floor((ctr[:, 0] + r - grid.origin_x) / res).astype(np.int64)
        r0 = np.floor((ctr[:, 1] - r - grid.origin_y) / res).astype(np.int64)
        r1 = np.floor((ctr[:, 1] + r - grid.origin_y) / res).astype(np.int64)
        c0, c1 = np.clip(c0, 0, grid.width - 1), np.clip(c1, -1, grid.width - 1)
        r0, r1 = np.clip(r0, 0, grid.height - 1), np.clip(r1, -1, grid.height - 1)
        nc, nr = np.maximum(c1 - c0 + 1, 0), np.maximum(r1 - r0 + 1, 0)
        n = nc * nr
        total = int(n.sum())
        if total:
            k = np.repeat(np.arange(len(boxes)), n)
            local = np.arange(total) - np.repeat(np.cumsum(n) - n, n)
            ncr = np.repeat(nc, n)
            row = np.repeat(r0, n) + local // ncr
            col = np.repeat(c0, n) + local % ncr
            px = grid.origin_x + (col + 0.5) * res - ctr[k, 0]
            py = grid.origin_y + (row + 0.5) * res - ctr[k, 1]
            c, s = np.cos(yaw[k]), np.sin(yaw[k])
            lx, ly = px * c + py * s, -px * s + py * c
            inside = (np.abs(lx) <= boxes[k, 2] / 2) & (np.abs(ly) <= boxes[k, 3] / 2)
            mask[(row * grid.width + col)[inside]] = True
    out: NDArray[np.bool_] = mask.reshape(grid.height, grid.width)
    return BevRaster(out, grid, frame_id)
