"""gevbev_core EvidenceField <-> gevbev_msgs EvidenceLayer / EvidentialMap."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from gevbev_msgs.msg import EvidenceLayer, EvidentialMap
from gevbev_msgs.msg import GridSpec as GridSpecMsg

from gevbev_core.cooperative.planner import EgoView
from gevbev_core.cpm.fusion import FusionResult, GridEvidence
from gevbev_core.cpm.select import road_cells_in_frame
from gevbev_core.data.types import BevRaster, GridSpec
from gevbev_core.errors import CpmDecodeError
from gevbev_core.evidential.field import EvidenceField, rasterize_shared
from gevbev_ros.bridge.arrays import from_seq, to_seq
from gevbev_ros.bridge.geometry import header, matrix_from_pose, ns_from_time, pose_from_matrix

LAYER_IDS = {"road": EvidenceLayer.LAYER_ROAD, "object": EvidenceLayer.LAYER_OBJECT}


def grid_to_msg(grid: GridSpec) -> GridSpecMsg:
    return GridSpecMsg(
        resolution=float(grid.resolution),
        width=grid.width,
        height=grid.height,
        origin_x=float(grid.origin_x),
        origin_y=float(grid.origin_y),
    )


def grid_from_msg(msg: Any, where: str = "grid") -> GridSpec:
    """GridSpec of a message; CpmDecodeError for a zero/negative or absurd grid."""
    res, w, h = float(msg.resolution), int(msg.width), int(msg.height)
    if not (res > 0 and np.isfinite(res)) or w <= 0 or h <= 0 or w * h > 2**24:
        raise CpmDecodeError(f"{where}: invalid grid {w} x {h} cells of {res} m")
    # float32 on the wire: round so 0.4 comes back as 0.4
    return GridSpec(
        round(res, 6), w, h, round(float(msg.origin_x), 4), round(float(msg.origin_y), 4)
    )


def field_to_layer(
    field: EvidenceField,
    layer: str,
    grid: GridSpec | None = None,
    raster: tuple[np.ndarray, np.ndarray] | None = None,
) -> EvidenceLayer:
    """EvidenceLayer of a field; with a grid also the evidence drawn at its observed cells
    (raster: field.rasterize(grid) when already drawn)."""
    if grid is None:
        cells, cell_ev = np.zeros(0, np.uint32), np.zeros((0, 2), np.float32)
    else:
        cells, cell_ev = raster if raster is not None else field.rasterize(grid)
    return EvidenceLayer(
        layer=LAYER_IDS[layer],
        nu=float(field.nu),
        centers_xy=to_seq(field.centers.ravel(), np.float32),
        evidence=to_seq(field.evidence.ravel(), np.float32),
        sigmas=to_seq(
            field.sigmas.ravel() if field.sigmas is not None else np.zeros(0), np.float32
        ),
        cell_index=to_seq(cells, np.uint32),
        cell_evidence=to_seq(cell_ev.ravel(), np.float32),
    )


def layer_to_field(msg: Any, frame_id: str, cell_size: float = 0.4) -> EvidenceField:
    """EvidenceField of an EvidenceLayer; CpmDecodeError when the arrays are inconsistent."""
    centers = from_seq(msg.centers_xy, np.float32)
    evidence = from_seq(msg.evidence, np.float32)
    sigmas = from_seq(msg.sigmas, np.float32)
    n = centers.size // 2
    if centers.size % 2 or evidence.size != 2 * n or sigmas.size not in (0, 4 * n):
        raise CpmDecodeError(
            f"EvidenceLayer: {centers.size} centre values, {evidence.size} evidence values, "
            f"{sigmas.size} sigma values do not describe the same N centres"
        )
    try:
        return EvidenceField(
            centers.reshape(n, 2),
            evidence.reshape(n, 2),
            sigmas.reshape(n, 4) if sigmas.size else None,
            frame_id,
            nu=float(msg.nu),
            cell_size=cell_size,
        )
    except ValueError as exc:
        raise CpmDecodeError(f"EvidenceLayer: {exc}") from exc


@dataclass(frozen=True)
class MapData:
    """A decoded EvidentialMap: both fields in `frame_id`, its pose in "map" and its grid;
    rasters: per layer the observed cells of `grid` and their evidence (the message's raster
    part), None when the message has none."""

    cav_id: str
    stamp_ns: int
    frame_id: str
    t_map_from_sensor: np.ndarray
    grid: GridSpec
    road: EvidenceField
    object: EvidenceField
    processing_time: float
    rasters: tuple[GridEvidence, GridEvidence] | None = None

    def on_grid(self, grid: GridSpec) -> tuple[GridEvidence, GridEvidence]:
        """(road, object) evidence on `grid` (same frame): the raster part when the map was
        rasterized on that grid, else both fields drawn there (one neighbour search)."""
        if self.rasters is not None and grid == self.grid:
            return self.rasters
        road, obj = GridEvidence.from_sources([self.road, self.object], grid)
        return road, obj


def map_to_msg(
    cav_id: str,
    stamp_ns: int,
    *,
    t_map_from_sensor: np.ndarray,
    grid: GridSpec,
    road: EvidenceField,
    obj: EvidenceField,
    processing_time: float = 0.0,
    with_cells: bool = True,
    rasters: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
) -> EvidentialMap:
    """EvidentialMap of both fields (frame: the fields'); with_cells adds the raster part
    (rasters: rasterize_shared([road, obj], grid) when the caller has it already)."""
    g = grid if with_cells else None
    per_layer: Sequence[tuple[np.ndarray, np.ndarray] | None] = [None, None]
    if with_cells:
        per_layer = rasters if rasters is not None else rasterize_shared([road, obj], grid)
    return EvidentialMap(
        header=header(stamp_ns, road.frame_id),
        cav_id=cav_id,
        sensor_pose=pose_from_matrix(t_map_from_sensor),
        grid=grid_to_msg(grid),
        road=field_to_layer(road, "road", g, per_layer[0]),
        object=field_to_layer(obj, "object", g, per_layer[1]),
        processing_time=float(processing_time),
    )


def prediction_messages(
    pred: Any,
    cav_id: str,
    stamp_ns: int,
    *,
    t_map_from_sensor: np.ndarray,
    grid: GridSpec,
    frame_id: str,
    processing_time: float,
    with_cells: bool,
    viewer: bool,
    rasters: Any = None,
) -> tuple[EvidentialMap | None, tuple[Any, ...]]:
    """A CAV's frame for the wire: the EvidentialMap of its Prediction (None unless both
    layers are evidence fields; the bev ablation's softmax maps are not) and, with viewer,
    its road layer's confidence and uncertainty OccupancyGrids (else ()); `rasters`: both
    layers rasterized on `grid` once for both (rasterize_shared; CavOutputs.rasters makes
    them whenever the map carries cells or a viewer listens)."""
    from gevbev_ros.bridge.grid import road_viewer_grids

    gaussian = isinstance(pred.road, EvidenceField) and isinstance(pred.object, EvidenceField)
    msg = None
    if gaussian:
        msg = map_to_msg(
            cav_id, stamp_ns, t_map_from_sensor=t_map_from_sensor, grid=grid, road=pred.road,
            obj=pred.object, processing_time=processing_time, with_cells=with_cells,
            rasters=rasters,
        )  # fmt: skip
    grids: tuple[Any, ...] = ()
    if viewer:
        grids = road_viewer_grids(
            pred.road, rasters, grid=grid, frame_id=frame_id, stamp_ns=stamp_ns
        )
    return msg, grids


def map_from_msg(msg: Any) -> MapData:
    """MapData of an EvidentialMap; CpmDecodeError when its arrays are inconsistent."""
    frame = msg.header.frame_id
    grid = grid_from_msg(msg.grid, "EvidentialMap.grid")
    road, obj = layer_to_field(msg.road, frame), layer_to_field(msg.object, frame)
    return MapData(
        cav_id=msg.cav_id,
        stamp_ns=ns_from_time(msg.header.stamp),
        frame_id=frame,
        t_map_from_sensor=matrix_from_pose(msg.sensor_pose),
        grid=grid,
        road=road,
        object=obj,
        processing_time=float(msg.processing_time),
        rasters=_rasters(msg, grid, (road, obj)),
    )


def _rasters(
    msg: Any, grid: GridSpec, fields: tuple[EvidenceField, EvidenceField]
) -> tuple[GridEvidence, GridEvidence] | None:
    """The raster part of both layers; None when a layer with centres has no cells (the map
    was published without its raster)."""
    out = []
    for part, f in zip((msg.road, msg.object), fields, strict=True):
        cells = from_seq(part.cell_index, np.uint32)
        if cells.size == 0 and len(f.centers):
            return None
        ev = from_seq(part.cell_evidence, np.float32)
        if ev.size != 2 * cells.size:
            raise CpmDecodeError(
                f"EvidenceLayer: {cells.size} cells but {ev.size} cell evidence values"
            )
        try:
            out.append(GridEvidence.from_raster(cells, ev.reshape(-1, 2), grid.num_cells))
        except ValueError as exc:
            raise CpmDecodeError(f"EvidenceLayer raster: {exc}") from exc
    return out[0], out[1]


def fused_map_to_msg(
    result: FusionResult,
    *,
    stamp_ns: int,
    frame_id: str,
    t_map_from_ego: np.ndarray,
    grid: GridSpec,
    nu: tuple[float, float],
) -> EvidentialMap:
    """The fused layers as an EvidentialMap raster (cav_id "fused", no centres): the observed
    cells of `grid` and their fused evidence; nu: the ego's fields' (road, object) range."""
    msg = EvidentialMap(
        header=header(stamp_ns, frame_id),
        cav_id="fused",
        sensor_pose=pose_from_matrix(t_map_from_ego),
        grid=grid_to_msg(grid),
    )
    for name, layer, layer_nu in (("road", result.road, nu[0]), ("object", result.object, nu[1])):
        part = getattr(msg, name)
        part.layer = LAYER_IDS[name]
        part.nu = float(layer_nu)
        cells = np.flatnonzero(layer.observed).astype(np.uint32)
        part.cell_index = to_seq(cells, np.uint32)
        part.cell_evidence = to_seq(layer.evidence[cells].ravel(), np.float32)
    return msg


def ego_view_from_msg(msg: Any, grid: GridSpec, hd_map: BevRaster | None) -> tuple[EgoView, str]:
    """(EgoView, sensor frame id) of the ego's own EvidentialMap for request planning: both
    layers on `grid` and, with an HD map, its road cells in the ego's frame (cpm_road);
    CpmDecodeError when the message is inconsistent."""
    data = map_from_msg(msg)
    road, obj = data.on_grid(grid)
    cells = None if hd_map is None else road_cells_in_frame(hd_map, grid, data.t_map_from_sensor)
    view = EgoView(
        data.stamp_ns, data.t_map_from_sensor, grid, road, obj, cells,
        nu=(data.road.nu, data.object.nu),
    )  # fmt: skip
    return view, data.frame_id
