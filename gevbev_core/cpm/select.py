"""Uncertainty-based CPM selection: the ego's request masks and a cooperative CAV's answer."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from gevbev_core.data.types import F32, F64, BevRaster, GridSpec

if TYPE_CHECKING:
    from gevbev_core.evidential.field import EvidenceField
    from gevbev_core.model.heads.keypoints import Keypoints

__all__ = [
    "CpmRequestData",
    "CpmResponseData",
    "EvidenceSource",
    "LayerEvidence",
    "Omitted",
    "StageTwoShare",
    "Strategy",
    "answer_layer",
    "draw_observed",
    "is_rigid",
    "make_request",
    "make_response",
    "planar",
    "requested_in_frame",
    "road_cells_in_frame",
]

BoolA = NDArray[np.bool_]
U32 = NDArray[np.uint32]


class Strategy(IntEnum):
    """Cared area of a request; values equal CpmRequest.STRATEGY_*."""

    ALL = 0  # CPM_all: the whole grid
    ROAD = 1  # CPM_road: road cells of the HD map


class EvidenceSource(Protocol):
    """What a CAV's evidence field offers (gevbev_core.evidential.EvidenceField fits)."""

    def draw(self, query_xy: F32) -> F32:
        """Evidence float32[M, 2] (e_fg, e_bg) at continuous points query_xy [M, 2]."""
        ...

    def observed(self, query_xy: F32) -> BoolA:
        """bool[M]: a centre point lies within nu of the query point."""
        ...


def _check(cond: bool, what: str) -> None:
    if not cond:
        raise ValueError(what)


def is_rigid(t: F64) -> bool:
    """Whether t is a finite 4x4 rigid transform (orthonormal rotation, det +1)."""
    t = np.asarray(t)
    if t.shape != (4, 4) or not np.all(np.isfinite(t)):
        return False
    r = t[:3, :3]
    return bool(
        np.allclose(r @ r.T, np.eye(3), atol=1e-6)
        and np.allclose(t[3], [0, 0, 0, 1])
        and np.linalg.det(r) > 0
    )


def planar(t: F64) -> tuple[F64, F64]:
    """(rotation float64[2, 2], translation float64[2]) of a 4x4 pose seen in BEV: its yaw and
    xy shift only, as gevbev_core.evidential.draw_in_frame and BEV boxes use it."""
    yaw = math.atan2(t[1, 0], t[0, 0])
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]]), np.asarray(t[:2, 3], np.float64)


def draw_observed(source: EvidenceSource, query_xy: F32) -> tuple[F32, BoolA]:
    """Evidence float32[M, 2] and observed bool[M]; one sweep when the source offers it."""
    both = getattr(source, "draw_observed", None)
    if both is not None:
        ev, obs = both(query_xy)
    else:
        ev, obs = source.draw(query_xy), source.observed(query_xy)
    return np.asarray(ev, np.float32).reshape(-1, 2), np.asarray(obs, bool)


def _cell_centers(grid: GridSpec, cells: NDArray[np.intp]) -> F64:
    """Float64[K, 2] centres of the row-major cells [K] of grid, as grid.cell_centers()[cells]
    (the same arithmetic) without computing the whole grid."""
    row, col = np.divmod(cells, grid.width)
    xs = grid.origin_x + (col + 0.5) * grid.resolution
    ys = grid.origin_y + (row + 0.5) * grid.resolution
    return np.stack([xs, ys], axis=1)


def requested_in_frame(
    request: CpmRequestData, t_coop_from_ego: F64
) -> tuple[tuple[NDArray[np.intp], F64], tuple[NDArray[np.intp], F64]]:
    """Per layer (road, object) the requested cells intp[K] and their centres float64[K, 2]
    moved into the coop's frame (t_coop_from_ego float64[4, 4], see planar)."""
    out = []
    for mask in (request.road_mask, request.object_mask):
        cells = np.flatnonzero(mask)
        out.append((cells, _centres_in_frame(request.grid, cells, t_coop_from_ego)))
    return out[0], out[1]


def _centres_in_frame(grid: GridSpec, cells: NDArray[np.intp], t_coop_from_ego: F64) -> F64:
    """float64[K, 2]: the centres of the ego grid's `cells` in the coop's frame."""
    rot, shift = planar(t_coop_from_ego)
    return _cell_centers(grid, cells) @ rot.T + shift


def make_request(u_ego: F32, cared: BoolA | None, u_threshold: float) -> BoolA:
    """Request mask bool[H*W] of one layer: u_ego >= u_threshold within the cared area.

    u_ego: float32[H*W] ego uncertainty per grid cell, 1.0 where unobserved (so unobserved
    cells are always requested when u_threshold <= 1). cared: bool[H*W] (CPM_road: the road
    cells of the HD map, see road_cells_in_frame) or None for the whole grid (CPM_all).
    """
    u = np.asarray(u_ego)
    _check(u.ndim == 1, f"make_request: u_ego must be [H*W], got shape {u.shape}")
    _check(0.0 <= u_threshold <= 1.0, f"make_request: u_threshold {u_threshold} not in [0, 1]")
    mask = u >= u_threshold
    if cared is not None:
        c = np.asarray(cared, bool)
        _check(c.shape == u.shape, f"make_request: cared {c.shape} must match u_ego {u.shape}")
        mask &= c
    return mask


def road_cells_in_frame(hd_map: BevRaster, grid: GridSpec, t_map_from_ego: F64) -> BoolA:
    """bool[H*W]: cells of the ego `grid` whose centre falls on a road cell of `hd_map`.

    hd_map is a raster in the world frame "map"; each ego cell centre is moved into "map" with
    t_map_from_ego (float64[4, 4], see planar) and looked up in the map cell it falls in.
    Centres outside the map raster are not road.
    """
    _check(hd_map.frame_id == "map", f"road_cells_in_frame: hd_map is in {hd_map.frame_id!r}")
    _check(is_rigid(t_map_from_ego), "road_cells_in_frame: t_map_from_ego must be rigid 4x4")
    rot, shift = planar(t_map_from_ego)
    xy_map = grid.cell_centers() @ rot.T + shift
    idx, inside = hd_map.grid.cell_of(xy_map)
    road = np.zeros(grid.num_cells, bool)
    road[inside] = hd_map.mask.ravel()[idx[inside]]
    return road


@dataclass(frozen=True)
class CpmRequestData:
    """A CPM request of the ego: per layer the requested cells of `grid` (ego frame).

    t_map_from_ego: float64[4, 4], ego sensor frame -> "map". road_mask / object_mask:
    bool[H*W] row-major over grid. deadline_ns: responses arriving later are not fused
    (None: no deadline). Times in ns. stage_two: the answers should carry the sender's
    stage-two share (proposals and keypoints); recipients: the CAV ids asked (empty: any);
    byte_budget: the most wire bytes a response should have (0: unlimited; the ego's estimate
    of what the link delivers before the deadline, gevbev_core.cooperative.budget).
    """

    ego_id: str
    seq: int
    stamp_ns: int
    t_map_from_ego: F64
    grid: GridSpec
    u_threshold: float
    strategy: Strategy
    road_mask: BoolA
    object_mask: BoolA
    deadline_ns: int | None = None
    stage_two: bool = False
    recipients: tuple[str, ...] = ()
    byte_budget: int = 0

    def __post_init__(self) -> None:
        _check(is_rigid(self.t_map_from_ego), "CpmRequestData.t_map_from_ego must be rigid 4x4")
        _check(
            0 <= self.byte_budget < 2**32,
            f"CpmRequestData.byte_budget {self.byte_budget} must fit uint32",
        )
        _check(0 <= self.seq < 2**32, f"CpmRequestData.seq {self.seq} must fit uint32")
        for name in ("road_mask", "object_mask"):
            m = getattr(self, name)
            _check(
                m.dtype == np.bool_ and m.shape == (self.grid.num_cells,),
                f"CpmRequestData.{name} must be bool[{self.grid.num_cells}], "
                f"got {m.dtype}{list(m.shape)}",
            )

    def asks(self, cav_id: str) -> bool:
        """Whether `cav_id` is asked to answer (listed, or no recipients given)."""
        return not self.recipients or cav_id in self.recipients

    def mask(self, layer: str) -> BoolA:
        """Request mask of layer "road" or "object"."""
        _check(layer in ("road", "object"), f"unknown layer {layer!r}: use 'road' or 'object'")
        return self.road_mask if layer == "road" else self.object_mask


@dataclass(frozen=True)
class LayerEvidence:
    """Answered cells of one layer: cells uint32[K] (request-grid indices, strictly
    increasing), evidence float32[K, 2] (e_fg, e_bg), finite and >= 0."""

    cells: U32 = field(default_factory=lambda: np.zeros(0, np.uint32))
    evidence: F32 = field(default_factory=lambda: np.zeros((0, 2), np.float32))

    def __post_init__(self) -> None:
        c, e = self.cells, self.evidence
        _check(c.dtype == np.uint32 and c.ndim == 1, f"cells must be uint32[K], got {c.dtype}")
        _check(
            e.dtype == np.float32 and e.shape == (c.shape[0], 2),
            f"evidence must be float32[{c.shape[0]}, 2], got {e.dtype}{list(e.shape)}",
        )
        _check(bool(np.all(np.diff(c.astype(np.int64)) > 0)), "cells must strictly increase")

    def __len__(self) -> int:
        return int(self.cells.shape[0])


@dataclass(frozen=True)
class StageTwoShare:
    """A CAV's stage-two share of one frame, in its sensor frame: its stage-one proposals
    boxes float64[P, 7] with scores float64[P], and the keypoints inside them (None: not
    shared). problems: why a part a sender sent could not be read (the decoder leaves that
    part out; the evidence of the response is still good)."""

    boxes: F64
    scores: F64
    keypoints: Keypoints | None = None
    problems: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        b, s = self.boxes, self.scores
        _check(
            b.ndim == 2 and b.shape[1] == 7, f"StageTwoShare.boxes must be [P, 7], got {b.shape}"
        )
        _check(s.shape == (b.shape[0],), f"StageTwoShare.scores must be [{b.shape[0]}]")

    @staticmethod
    def empty() -> StageTwoShare:
        return StageTwoShare(np.zeros((0, 7)), np.zeros(0))


@dataclass(frozen=True)
class Omitted:
    """What a response left out to fit the request's byte budget: cells with evidence per
    layer, and whether the stage-two keypoints were. Cells a budgeted answer never drew are
    counted by the sender's own map (Responder: an estimate, off by the cells at its
    coverage's edge)."""

    road: int = 0
    object: int = 0
    keypoints: bool = False

    @property
    def any(self) -> bool:
        return bool(self.road or self.object or self.keypoints)


@dataclass(frozen=True)
class CpmResponseData:
    """A cooperative CAV's answer to the request `request_seq` of `ego_id`: per layer the
    answered cells of the request's grid (ego frame) and the coop's evidence there.

    t_map_from_sender: float64[4, 4], the sender's sensor frame -> "map"; stamp_ns: the
    sender's LiDAR time; u_coop: the threshold it answered with (see answer_layer); share:
    its proposals (and keypoints when the request asked for stage two), or None; omitted:
    what it left out to fit the request's byte budget."""

    sender_id: str
    ego_id: str
    request_seq: int
    stamp_ns: int
    t_map_from_sender: F64
    u_coop: float
    road: LayerEvidence
    object: LayerEvidence
    share: StageTwoShare | None = None
    omitted: Omitted = field(default_factory=Omitted)

    def __post_init__(self) -> None:
        _check(is_rigid(self.t_map_from_sender), "CpmResponseData.t_map_from_sender: rigid 4x4")
        _check(0.0 < self.u_coop <= 1.0, f"CpmResponseData.u_coop {self.u_coop} not in (0, 1]")

    def layer(self, name: str) -> LayerEvidence:
        _check(name in ("road", "object"), f"unknown layer {name!r}: use 'road' or 'object'")
        return self.road if name == "road" else self.object


def answer_layer(
    request_mask: BoolA,
    grid: GridSpec,
    t_coop_from_ego: F64,
    source: EvidenceSource,
    u_coop: float = 1.0,
) -> LayerEvidence:
    """The coop's answer for one layer: requested cells where it has evidence.

    The requested cells' centres are moved into the coop's frame with t_coop_from_ego
    (float64[4, 4], see planar) and its field is drawn exactly there (no resampling).
    A cell is answered when the coop observes it and u = 2 / (2 + e_fg + e_bg) < u_coop,
    tested as e_fg + e_bg > 2 / u_coop - 2 (for u_coop = 1: any evidence > 0 at all).
    """
    _check(0.0 < u_coop <= 1.0, f"answer_layer: u_coop {u_coop} not in (0, 1]")
    _check(request_mask.shape == (grid.num_cells,), "answer_layer: mask must be bool[H*W]")
    req = np.flatnonzero(request_mask)
    if req.size == 0:
        return LayerEvidence()
    rot, shift = planar(t_coop_from_ego)
    q = (_cell_centers(grid, req) @ rot.T + shift).astype(np.float32)
    ev, obs = draw_observed(source, q)
    keep = obs & (ev.astype(np.float64).sum(axis=1) > 2.0 / u_coop - 2.0)
    return LayerEvidence(req[keep].astype(np.uint32), np.ascontiguousarray(ev[keep]))


def _answer_fields(
    request: CpmRequestData,
    t_coop_from_ego: F64,
    field_road: EvidenceField,
    field_object: EvidenceField,
    u_coop: float,
) -> tuple[LayerEvidence, LayerEvidence]:
    """answer_layer for both layers with the same values: the cells requested in both layers
    are drawn in one neighbour search when the fields share their centres, the others by
    their own field."""
    from gevbev_core.evidential.field import draw_observed_shared

    _check(0.0 < u_coop <= 1.0, f"answer_layer: u_coop {u_coop} not in (0, 1]")

    def moved(cells: NDArray[np.intp]) -> F32:
        return _centres_in_frame(request.grid, cells, t_coop_from_ego).astype(np.float32)

    road, obj = request.road_mask, request.object_mask
    both, road_only, obj_only = (np.flatnonzero(m) for m in (road & obj, road & ~obj, obj & ~road))
    shared = draw_observed_shared([field_road, field_object], moved(both))
    own = (field_road.draw_observed(moved(road_only)), field_object.draw_observed(moved(obj_only)))
    out = []
    for (ev_b, obs_b), (ev_o, obs_o), only in zip(shared, own, (road_only, obj_only), strict=True):
        cells = np.concatenate([both, only])
        order = np.argsort(cells, kind="stable")
        ev = np.concatenate([ev_b, ev_o])[order]
        obs = np.concatenate([obs_b, obs_o])[order]
        keep = obs & (ev.astype(np.float64).sum(axis=1) > 2.0 / u_coop - 2.0)
        out.append(LayerEvidence(cells[order][keep].astype(np.uint32), ev[keep]))
    return out[0], out[1]


def make_response(
    request: CpmRequestData,
    field_road: EvidenceSource,
    field_object: EvidenceSource,
    t_map_from_coop: F64,
    u_coop: float = 1.0,
    *,
    sender_id: str,
    stamp_ns: int,
    share: StageTwoShare | None = None,
) -> CpmResponseData:
    """Answer both layers of `request` from the coop's own fields (coop frame), carrying
    `share` (the coop's stage-two share of that frame) along.

    t_map_from_coop: float64[4, 4], the coop's sensor frame -> "map"; the requested cell
    centres go ego -> map -> coop, t_coop_from_ego = inv(t_map_from_coop) @ t_map_from_ego.
    """
    _check(is_rigid(t_map_from_coop), "make_response: t_map_from_coop must be rigid 4x4")
    # imported here: the evidential package loads torch, which the ego's modules avoid
    from gevbev_core.evidential.field import EvidenceField

    t_coop_from_ego = np.linalg.inv(t_map_from_coop) @ request.t_map_from_ego
    if isinstance(field_road, EvidenceField) and isinstance(field_object, EvidenceField):
        road, obj = _answer_fields(request, t_coop_from_ego, field_road, field_object, u_coop)
    else:
        road = answer_layer(request.road_mask, request.grid, t_coop_from_ego, field_road, u_coop)
        obj = answer_layer(
            request.object_mask, request.grid, t_coop_from_ego, field_object, u_coop
        )
    return CpmResponseData(
        sender_id=sender_id,
        ego_id=request.ego_id,
        request_seq=request.seq,
        stamp_ns=stamp_ns,
        t_map_from_sender=np.asarray(t_map_from_coop, np.float64),
        u_coop=u_coop,
        road=road,
        object=obj,
        share=share,
    )
