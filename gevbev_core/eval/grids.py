"""Ground truth on the evaluation grid: road from the 0.2 m raster, objects from the GT boxes."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from gevbev_core.boxes.ops import points_in_any_box
from gevbev_core.data.types import BevRaster, GridSpec

__all__ = ["EVAL_EXTENT", "eval_grid", "object_gt", "road_gt", "sample_raster"]

B = NDArray[np.bool_]
Fl = NDArray[np.floating]

#: Half size (m) of the square evaluation grid around the ego's sensor (paper: +-50 m).
EVAL_EXTENT = 50.0
#: Points exactly on a raster cell edge go to the cell on the +x / +y side. The 0.4 m cell
#: centres of the evaluation grid all lie on corners of the 0.2 m raster; without this shift
#: float rounding would pick one of the four neighbours at random.
_EDGE_SHIFT = 1e-6


def eval_grid(res: float = 0.4, extent: float = EVAL_EXTENT) -> GridSpec:
    """The evaluation grid in the ego's sensor frame: GridSpec.centered(extent, res)."""
    return GridSpec.centered(extent, res)


def sample_raster(raster: BevRaster, xy: Fl) -> tuple[B, B]:
    """Nearest-cell lookup of `raster` at points xy float[M, 2] of the raster's frame.

    Returns (value bool[M], inside bool[M]): the value of the raster cell that holds the point
    (a point on a cell edge counts to the cell on its +x / +y side) and whether the point lies
    on the raster at all (value False outside).
    """
    g = raster.grid
    p = np.asarray(xy, np.float64).reshape(-1, 2)
    c = np.floor((p[:, 0] - g.origin_x) / g.resolution + _EDGE_SHIFT).astype(np.int64)
    r = np.floor((p[:, 1] - g.origin_y) / g.resolution + _EDGE_SHIFT).astype(np.int64)
    inside = (c >= 0) & (c < g.width) & (r >= 0) & (r < g.height)
    value = np.zeros(len(p), np.bool_)
    value[inside] = raster.mask[r[inside], c[inside]]
    return value, np.asarray(inside, np.bool_)


def road_gt(raster: BevRaster | None, grid: GridSpec) -> tuple[B, B]:
    """Road GT of the grid's cells (row-major, bool[H*W]) and the cells evaluated bool[H*W].

    The ego's road raster is sampled at the cell centres (sample_raster); at the raster's own
    resolution and extent this is the raster itself. Cells off the raster are not evaluated;
    without a raster (V2V4Real) no cell is.
    """
    if raster is None:
        none = np.zeros(grid.num_cells, np.bool_)
        return none, none.copy()
    return sample_raster(raster, grid.cell_centers())


def object_gt(boxes: Fl, grid: GridSpec) -> B:
    """Bool[H*W]: the cell centre lies inside a GT box's BEV footprint (boxes float[K, 7] in the
    grid's frame, boundary included); every cell is evaluated."""
    return points_in_any_box(grid.cell_centers(), np.asarray(boxes, np.float64).reshape(-1, 7))
