"""Evidence fusion at the ego: own evidence plus the CPM responses' evidence, summed per cell."""

from __future__ import annotations

import dataclasses
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from gevbev_core.cpm.select import (
    CpmRequestData,
    CpmResponseData,
    EvidenceSource,
    LayerEvidence,
    draw_observed,
)
from gevbev_core.data.types import F32, GridSpec

__all__ = [
    "FusedLayer",
    "FusionResult",
    "FusionStats",
    "GridEvidence",
    "fuse",
    "fuse_layer",
    "share_all_request",
]

BoolA = NDArray[np.bool_]
LAYERS = ("road", "object")


def _probs_uncertainty(evidence: F32) -> tuple[F32, F32]:
    """Dirichlet (K = 2) of evidence float32[N, 2]: p float32[N, 2] = alpha / S, u float32[N]
    = 2 / S, with alpha = evidence + 1 and S = sum alpha; as evidential.probs_uncertainty,
    computed in float64 and without importing torch (the ROS nodes use this module)."""
    alpha = np.asarray(evidence, np.float64) + 1.0
    s = alpha[:, 0] + alpha[:, 1]  # as alpha.sum(axis=1), without the row-wise reduction
    return (alpha / s[:, None]).astype(np.float32), (2.0 / s).astype(np.float32)


@dataclass(frozen=True)
class GridEvidence:
    """One layer's evidence on a grid: evidence float32[H*W, 2] (0 where unobserved), observed
    bool[H*W] (a centre point within nu of the cell centre)."""

    evidence: F32
    observed: BoolA

    def __post_init__(self) -> None:
        e, o = self.evidence, self.observed
        if e.dtype != np.float32 or e.ndim != 2 or e.shape[1] != 2:
            raise ValueError(f"GridEvidence.evidence must be float32[H*W, 2], got {e.shape}")
        if o.dtype != np.bool_ or o.shape != (e.shape[0],):
            raise ValueError(f"GridEvidence.observed must be bool[{e.shape[0]}], got {o.shape}")
        if not np.all(np.isfinite(e)) or np.any(e < 0):
            raise ValueError("GridEvidence.evidence must be finite and >= 0")

    def uncertainty(self) -> F32:
        """u float32[H*W] = 2 / (2 + e_fg + e_bg), 1.0 where unobserved: make_request's input."""
        return np.where(self.observed, self.probs_uncertainty[1], np.float32(1.0))

    @cached_property
    def probs_uncertainty(self) -> tuple[F32, F32]:
        """(p float32[H*W, 2], u float32[H*W]) of the evidence alone (observed or not), once:
        fusion only recomputes the cells that responses touch. Read-only."""
        p, u = _probs_uncertainty(self.evidence)
        p.flags.writeable = False
        u.flags.writeable = False
        return p, u

    @staticmethod
    def from_raster(cells: NDArray[np.integer], evidence: F32, num_cells: int) -> GridEvidence:
        """The layer of a raster: observed cells uint[K] of a grid of num_cells cells, their
        evidence float32[K, 2] (EvidenceField.rasterize's output); ValueError if it does not
        fit the grid."""
        idx = np.asarray(cells, np.int64)
        ev_k = np.asarray(evidence, np.float32).reshape(-1, 2)
        if idx.shape != (ev_k.shape[0],) or (
            idx.size and (idx.min() < 0 or idx.max() >= num_cells)
        ):
            raise ValueError(f"GridEvidence.from_raster: {idx.size} cells do not fit {num_cells}")
        ev = np.zeros((num_cells, 2), np.float32)
        obs = np.zeros(num_cells, np.bool_)
        ev[idx], obs[idx] = ev_k, True
        return GridEvidence(ev, obs)

    @staticmethod
    def from_source(source: EvidenceSource, grid: GridSpec) -> GridEvidence:
        """Draw a field at every cell centre of `grid` (same frame as the field)."""
        ev, obs = draw_observed(source, grid.cell_centers().astype(np.float32))
        return GridEvidence(np.where(obs[:, None], ev, np.float32(0)), obs)

    @staticmethod
    def from_sources(sources: Sequence[EvidenceSource], grid: GridSpec) -> list[GridEvidence]:
        """from_source of every source, the same values up to float rounding. EvidenceFields
        on the grid's own cells (the ego's map on the ego's grid) are summed by stencils
        (evidential/lattice.py); others that share their centres (the road and object layers
        of one map) are drawn in one neighbour search."""
        # imported here: the evidential package loads torch, which the ego's modules avoid
        from gevbev_core.evidential.field import EvidenceField, draw_observed_shared
        from gevbev_core.evidential.lattice import rasterize_on_lattice

        fields = [s for s in sources if isinstance(s, EvidenceField)]
        on_lattice = rasterize_on_lattice(fields, grid) if len(fields) == len(sources) else None
        if on_lattice is not None:
            return [GridEvidence.from_raster(i, e, grid.num_cells) for i, e in on_lattice]
        if len(fields) < 2 or len(fields) != len(sources):
            return [GridEvidence.from_source(s, grid) for s in sources]
        q = grid.cell_centers().astype(np.float32)
        drawn = draw_observed_shared(fields, q)
        return [GridEvidence(np.where(obs[:, None], ev, np.float32(0)), obs) for ev, obs in drawn]


@dataclass(frozen=True)
class FusedLayer:
    """Fused layer on the request grid: evidence float32[H*W, 2], p float32[H*W, 2] (p_fg,
    p_bg), u float32[H*W], observed bool[H*W] (by the ego or answered by a used response)."""

    evidence: F32
    p: F32
    u: F32
    observed: BoolA


@dataclass(frozen=True)
class FusionStats:
    """What happened to the responses: used once, late (after the deadline), duplicate (same
    sender and seq again), stale (for another ego or request seq), invalid (cells outside the
    request or bad evidence); used_index: positions (increasing) in fuse()'s `responses` of
    the ones fused; cells_by_sender: sender -> (road cells, object cells) used; missing:
    expected senders (sorted) of which no response was used; problems: one line per dropped
    response, for the log."""

    used_index: tuple[int, ...] = ()
    late: int = 0
    duplicate: int = 0
    stale: int = 0
    invalid: int = 0
    cells_by_sender: dict[str, tuple[int, int]] = field(default_factory=dict)
    missing: tuple[str, ...] = ()
    problems: tuple[str, ...] = ()

    @property
    def used(self) -> int:
        """How many responses were fused."""
        return len(self.used_index)


@dataclass(frozen=True)
class FusionResult:
    road: FusedLayer
    object: FusedLayer
    stats: FusionStats


def _rows(x: F32) -> NDArray[np.complex64]:
    """complex64[N] view of a C-contiguous float32[N, 2]: (x[:, 0], x[:, 1]) as one item."""
    return np.ascontiguousarray(x).view(np.complex64).reshape(-1)


def fuse_layer(ego: GridEvidence, answers: Sequence[LayerEvidence]) -> FusedLayer:
    """Evidence summation e = e_ego + sum of the answers' e at their cells (alpha = e + 1).

    The answers must already be valid for this grid (see fuse); the sum runs in float64.
    Only the answered cells are recomputed; the others keep the ego's own values.
    """
    touched_mask = np.zeros(ego.observed.shape, np.bool_)
    for a in answers:
        touched_mask[a.cells] = True
    observed = ego.observed | touched_mask
    p0, u0 = ego.probs_uncertainty
    evidence, p, u = ego.evidence.copy(), p0.copy(), u0.copy()
    touched = np.flatnonzero(touched_mask)  # sorted union of the answered cells
    if touched.size == 0:
        return FusedLayer(evidence, p, u, observed)
    slot = np.cumsum(touched_mask, dtype=np.intp)
    slot -= 1  # slot[cell]: the cell's row in `touched`
    # (e_fg, e_bg) rows viewed as one complex item each: a row gathers / scatters as one item,
    # and complex additions are the float64 additions of both components.
    acc = _rows(ego.evidence)[touched].astype(np.complex128)
    for a in answers:
        acc[slot[a.cells]] += _rows(a.evidence)  # cells of one answer are unique
    fused = np.ascontiguousarray(acc.astype(np.complex64)).view(np.float32).reshape(-1, 2)
    _rows(evidence)[touched] = _rows(fused)
    p_t, u[touched] = _probs_uncertainty(fused)
    _rows(p)[touched] = _rows(p_t)
    return FusedLayer(evidence, p, u, observed)


def _problem(layer: LayerEvidence, mask: BoolA) -> str | None:
    if len(layer) == 0:
        return None
    if int(layer.cells[-1]) >= mask.size:
        return f"cell {int(layer.cells[-1])} outside the grid of {mask.size}"
    if not np.all(mask[layer.cells]):
        return f"{int(np.sum(~mask[layer.cells]))} cells were not requested"
    if not np.all(np.isfinite(layer.evidence)) or np.any(layer.evidence < 0):
        return "evidence is NaN, infinite or negative"
    return None


def fuse(
    request: CpmRequestData,
    ego_road: GridEvidence,
    ego_object: GridEvidence,
    responses: Sequence[CpmResponseData],
    *,
    arrival_ns: Sequence[int] | None = None,
    expected_senders: Collection[str] = (),
) -> FusionResult:
    """Fuse the ego's layers with the responses to `request`, in arrival order.

    A response is late when its arrival time (arrival_ns[i], or its stamp_ns when arrival_ns
    is None) exceeds request.deadline_ns; late, stale, invalid and repeated (same sender and
    seq: the first valid copy counts) responses are not fused, only counted. A missing
    response is simply absent; those of `expected_senders` (e.g. the request's recipients)
    are listed in stats.missing. For the share-all reference, the coops answer
    share_all_request(request) and that request is fused.
    """
    n = request.grid.num_cells
    for name, ego in (("road", ego_road), ("object", ego_object)):
        if ego.evidence.shape[0] != n:
            raise ValueError(f"fuse: ego_{name} has {ego.evidence.shape[0]} cells, grid {n}")
    if arrival_ns is not None and len(arrival_ns) != len(responses):
        raise ValueError(f"fuse: {len(arrival_ns)} arrival times for {len(responses)} responses")
    used: list[CpmResponseData] = []
    used_index: list[int] = []
    seen: set[str] = set()
    counts = {"late": 0, "duplicate": 0, "stale": 0, "invalid": 0}
    problems: list[str] = []
    for i, r in enumerate(responses):
        t = r.stamp_ns if arrival_ns is None else arrival_ns[i]
        why: str | None = None
        if r.ego_id != request.ego_id or r.request_seq != request.seq:
            kind, why = "stale", f"answers {r.ego_id!r} seq {r.request_seq}"
        elif request.deadline_ns is not None and t > request.deadline_ns:
            kind, why = "late", f"arrived {t - request.deadline_ns} ns after the deadline"
        elif r.sender_id in seen:
            kind, why = "duplicate", f"second response for seq {r.request_seq}"
        else:
            kind = "invalid"
            for name in LAYERS:
                p = _problem(r.layer(name), request.mask(name))
                if p is not None:
                    why = f"{name} layer: {p}"
                    break
        if why is not None:
            counts[kind] += 1
            problems.append(f"response {i} from {r.sender_id!r} dropped ({kind}): {why}")
            continue
        seen.add(r.sender_id)
        used.append(r)
        used_index.append(i)
    stats = FusionStats(
        used_index=tuple(used_index),
        cells_by_sender={r.sender_id: (len(r.road), len(r.object)) for r in used},
        missing=tuple(sorted(set(expected_senders) - seen)),
        problems=tuple(problems),
        **counts,
    )
    road = fuse_layer(ego_road, [r.road for r in used])
    obj = fuse_layer(ego_object, [r.object for r in used])
    return FusionResult(road, obj, stats)


def share_all_request(request: CpmRequestData) -> CpmRequestData:
    """The same request asking for every cell of the grid in both layers (share-all baseline)."""
    full = np.ones(request.grid.num_cells, bool)
    return dataclasses.replace(request, road_mask=full, object_mask=full.copy())
