"""BEV rasters <-> nav_msgs/OccupancyGrid (viewer layers and the HD-map road raster)."""

from __future__ import annotations

from typing import Any

import numpy as np
from geometry_msgs.msg import Point, Pose, Quaternion
from nav_msgs.msg import MapMetaData, OccupancyGrid

from gevbev_core.data.types import BevRaster, GridSpec
from gevbev_ros.bridge.arrays import from_seq, to_seq
from gevbev_ros.bridge.geometry import header, time_from_ns


def to_occupancy_grid(
    values: np.ndarray, grid: GridSpec, frame_id: str, stamp_ns: int
) -> OccupancyGrid:
    """OccupancyGrid of values int8[H, W] (0..100, -1 unknown) on grid (rows along +y)."""
    if values.shape != (grid.height, grid.width):
        raise ValueError(f"values {values.shape} do not match grid {grid.height}x{grid.width}")
    info = MapMetaData(
        map_load_time=time_from_ns(stamp_ns),
        resolution=float(grid.resolution),
        width=grid.width,
        height=grid.height,
        origin=Pose(
            position=Point(x=float(grid.origin_x), y=float(grid.origin_y), z=0.0),
            orientation=Quaternion(w=1.0),
        ),
    )
    return OccupancyGrid(
        header=header(stamp_ns, frame_id), info=info, data=to_seq(values.ravel(), np.int8)
    )


def raster_to_occupancy_grid(raster: BevRaster, stamp_ns: int) -> OccupancyGrid:
    """Mask cells 100, others 0."""
    return to_occupancy_grid(
        np.where(raster.mask, 100, 0).astype(np.int8), raster.grid, raster.frame_id, stamp_ns
    )


def occupancy_grid_values(msg: Any) -> tuple[np.ndarray, GridSpec]:
    """(values int8[H, W], rows along +y; the grid) of an OccupancyGrid; ValueError for a
    rotated origin or data that does not fill the grid."""
    info = msg.info
    q = info.origin.orientation
    if abs(q.x) + abs(q.y) + abs(q.z) > 1e-9:
        raise ValueError("OccupancyGrid with a rotated origin is not supported")
    grid = GridSpec(
        round(float(info.resolution), 6),  # float32 on the wire: 0.2 arrives as 0.20000000298
        int(info.width),
        int(info.height),
        float(info.origin.position.x),
        float(info.origin.position.y),
    )
    data = from_seq(msg.data, np.int8)
    if data.size != grid.num_cells:
        raise ValueError(f"OccupancyGrid data has {data.size} cells, info says {grid.num_cells}")
    return data.reshape(grid.height, grid.width), grid


def occupancy_grid_to_raster(msg: Any, threshold: int = 50) -> BevRaster:
    """BevRaster of cells >= threshold; the grid origin must not be rotated."""
    values, grid = occupancy_grid_values(msg)
    return BevRaster(values >= threshold, grid, msg.header.frame_id)


def confidence_grids(
    cells: np.ndarray,
    p_fg: np.ndarray,
    u: np.ndarray,
    *,
    grid: GridSpec,
    frame_id: str,
    stamp_ns: int,
) -> tuple[OccupancyGrid, OccupancyGrid]:
    """Viewer twins of one evidential layer: (confidence p_fg, uncertainty u) as
    OccupancyGrids in percent, -1 where unobserved; cells int[K]: the observed cells of grid,
    p_fg / u float[K] there."""
    shape = (grid.height, grid.width)
    out = []
    for values in (p_fg, u):
        data = np.full(grid.num_cells, -1, np.int8)
        data[cells] = np.round(100 * np.asarray(values, np.float64))
        out.append(to_occupancy_grid(data.reshape(shape), grid, frame_id, stamp_ns))
    return out[0], out[1]


def fused_layer_grids(
    layer: Any, *, grid: GridSpec, frame_id: str, stamp_ns: int
) -> tuple[OccupancyGrid, OccupancyGrid]:
    """confidence_grids of a fused layer (cpm.fusion.FusedLayer: p, u, observed over grid)."""
    cells = np.flatnonzero(layer.observed)
    return confidence_grids(
        cells, layer.p[cells, 0], layer.u[cells], grid=grid, frame_id=frame_id, stamp_ns=stamp_ns
    )


def road_viewer_grids(
    road: Any, rasters: Any, *, grid: GridSpec, frame_id: str, stamp_ns: int
) -> tuple[OccupancyGrid, OccupancyGrid]:
    """confidence_grids of a CAV's own road layer: from `rasters` (rasterize_shared of its
    evidence fields: the road's observed cells and evidence) when given, else from the
    field's own rasterize (the bev ablation's softmax field: probabilities, uncertainty)."""
    from gevbev_core.evidential.dirichlet import probs_uncertainty

    if rasters is not None:
        cells, evidence = rasters[0]
        prob, u = probs_uncertainty(evidence)
    else:
        cells, prob, u = road.rasterize(grid)
    return confidence_grids(cells, prob[:, 0], u, grid=grid, frame_id=frame_id, stamp_ns=stamp_ns)
