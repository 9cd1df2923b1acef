"""Evidence fields: Dirichlet evidence drawn at any BEV point from Gaussian-weighted centres."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from gevbev_core.data.types import GridSpec
from gevbev_core.evidential.neighbours import CentreTable, PackedRows, QueryPairs, pair_blocks

__all__ = ["EvidenceField", "draw_in_frame", "draw_observed_shared", "rasterize_shared"]

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

#: Default range nu (m) within which a centre contributes evidence and makes a point observed.
NU_DEFAULT = 2.0
#: Default cell size (m) of the Gaussian-free variants (the distribution head's 0.4 m cells).
CELL_DEFAULT = 0.4
#: Distances within this fraction of nu below nu count as "not within nu": grids whose spacing
#: divides nu (0.4 m cells, nu = 2 m) then decide their exact-nu pairs the same way whatever the
#: float rounding of the coordinates. A float32 distance between points up to 50 m out is off
#: by up to ~5e-6 m, so the margin (2e-5 m at nu = 2 m) must be above that (1e-6 was not).
BOUNDARY_TOL = 1e-5


def half_inv_var(sigmas: NDArray[np.floating]) -> F32:
    """0.5 / sigma^2 float32[N, 4] of sigmas float[N, 4] (computed in float64), clipped into
    [tiny, max] of float32: for absurd sigmas the Gaussian weight at offset 0 stays exactly 1
    (never 0 * inf = NaN) and any other offset's weight stays 0 or a float (never NaN)."""
    f32 = np.finfo(np.float32)
    h = 0.5 / np.asarray(sigmas, np.float64) ** 2
    return np.clip(h, float(f32.tiny), float(f32.max)).astype(np.float32)


def _as_f32(x: NDArray[np.floating], cols: int, what: str) -> F32:
    with np.errstate(over="ignore"):  # beyond float32 becomes inf: refused by the checks
        arr = np.ascontiguousarray(x, np.float32)
    if arr.ndim != 2 or arr.shape[1] != cols:
        raise ValueError(f"EvidenceField.{what} must be [N, {cols}], got {arr.shape}")
    return arr


@dataclass(frozen=True)
class EvidenceField:
    """Sparse evidential BEV map of one CAV layer (road or objects) in `frame_id`.

    centers: float32[N, 2] (m); evidence: float32[N, 2] = (o_fg, o_bg) >= 0; sigmas:
    float32[N, 4] = (sx_fg, sy_fg, sx_bg, sy_bg) > 0 (m, sigma_0 already added) or None.

    With sigmas, the evidence at x is e_k(x) = sum over centres c with |x - c| < nu of
    o_k(c) * exp(-0.5 * ((dx / sx_k(c))^2 + (dy / sy_k(c))^2)) (method.md section 4; no
    normalising constant). Without sigmas (EviBEV / BEV ablations) evidence lives only on
    cells: the plane is cut into cells of `cell_size` anchored at the frame origin (cell
    (i, j) = [i*s, (i+1)*s) x [j*s, (j+1)*s)), a query gets the sum of the evidences of the
    centres in its own cell, and 0 elsewhere. In both cases a point is observed when a centre
    lies strictly within nu (metric distance, paper section Evaluation); an observed point may
    carry zero evidence (u = 1).

    The first query (or prepare()) builds search structures that are kept with the field:
    treat its arrays as read-only afterwards.
    """

    centers: F32
    evidence: F32
    sigmas: F32 | None
    frame_id: str
    nu: float = NU_DEFAULT
    cell_size: float = CELL_DEFAULT

    def __post_init__(self) -> None:
        c = _as_f32(self.centers, 2, "centers")
        if not np.isfinite(c).all():
            raise ValueError("EvidenceField.centers must be finite")
        e = _as_f32(self.evidence, 2, "evidence")
        if e.shape[0] != c.shape[0]:
            raise ValueError(f"EvidenceField.evidence has {e.shape[0]} rows, centers {len(c)}")
        if not (np.isfinite(e).all() and (e >= 0).all()):
            raise ValueError("EvidenceField.evidence must be finite and >= 0 (apply relu)")
        object.__setattr__(self, "centers", c)
        object.__setattr__(self, "evidence", e)
        if self.sigmas is not None:
            s = _as_f32(self.sigmas, 4, "sigmas")
            if s.shape[0] != c.shape[0] or not (np.isfinite(s).all() and (s > 0).all()):
                raise ValueError(
                    "EvidenceField.sigmas must be [N, 4], finite and > 0 (add sigma_0)"
                )
            object.__setattr__(self, "sigmas", s)
        if not (self.nu > 0 and self.cell_size > 0):
            raise ValueError(
                f"EvidenceField nu and cell_size must be > 0: {self.nu}, {self.cell_size}"
            )

    def __len__(self) -> int:
        return int(self.centers.shape[0])

    @staticmethod
    def empty(frame_id: str, *, gaussian: bool = True, nu: float = NU_DEFAULT) -> EvidenceField:
        z2 = np.zeros((0, 2), np.float32)
        sig = np.zeros((0, 4), np.float32) if gaussian else None
        return EvidenceField(z2, z2.copy(), sig, frame_id, nu)

    def prepare(self) -> EvidenceField:
        """Build the per-field search structures now (done lazily by the first query anyway):
        a node calls this when its prediction is made so that answering a request later only
        evaluates the field. Returns self."""
        _ = self._fast
        return self

    @cached_property
    def _fast(self) -> _FastField | None:
        return _FastField.build(self)

    def draw(self, query_xy: NDArray[np.floating]) -> F32:
        """Float32[M, 2] evidence (e_fg, e_bg) at query points float[M, 2] of this frame."""
        return self._evaluate(query_xy, want_evidence=True)[0]

    def observed(self, query_xy: NDArray[np.floating]) -> NDArray[np.bool_]:
        """Bool[M]: a centre lies strictly within nu of the query point."""
        return self._evaluate(query_xy, want_evidence=False)[1]

    def draw_observed(self, query_xy: NDArray[np.floating]) -> tuple[F32, NDArray[np.bool_]]:
        """Evidence float32[M, 2] and observed bool[M] in one neighbour sweep."""
        return self._evaluate(query_xy, want_evidence=True)

    def rasterize(self, grid: GridSpec) -> tuple[NDArray[np.uint32], F32]:
        """Observed cells of `grid` (cell centre observed): row-major cell index uint32[M] in
        increasing order and their evidence float32[M, 2] drawn at the cell centres."""
        return rasterize_shared([self], grid)[0]

    def _evaluate(
        self, query_xy: NDArray[np.floating], *, want_evidence: bool
    ) -> tuple[F32, NDArray[np.bool_]]:
        q = np.asarray(query_xy, np.float64).reshape(-1, 2)
        m = len(q)
        # One spare slot: blocks point missing pairs at index m and may write garbage there.
        ev = np.zeros((m + 1, 2), np.float32)
        obs = np.zeros(m + 1, np.bool_)
        if m == 0 or len(self) == 0:
            return ev[:m], obs[:m]
        gauss = want_evidence and self.sigmas is not None
        fast = self._fast
        if fast is not None:  # the kept centre table; the block sweep below is for spread fields
            ev, obs = ev[:m], obs[:m]
            _fast_sweep(fast.table, [(fast, ev)] if gauss else [], q, obs)
            if want_evidence and self.sigmas is None:
                ev[:] = self._cell_evidence(q)
            return ev, obs
        cols: list[F32] = []
        if gauss:
            assert self.sigmas is not None
            # Per class k: half inverse variances along x and y and the evidence, with a
            # dummy centre at index N (no evidence) for the blocks' missing pairs.
            inv = np.ones((len(self) + 1, 4), np.float32)
            inv[:-1] = half_inv_var(self.sigmas)
            o = np.zeros((len(self) + 1, 2), np.float32)
            o[:-1] = self.evidence
            cols = [np.ascontiguousarray(x) for x in (inv[:, 0], inv[:, 1], o[:, 0])]
            cols += [np.ascontiguousarray(x) for x in (inv[:, 2], inv[:, 3], o[:, 1])]
        acc = [np.zeros(m + 1, np.float32), np.zeros(m + 1, np.float32)]
        cached_ia: object = None
        per_c: list[F32] = []
        reach = self.nu * (1.0 - BOUNDARY_TOL)
        for blk in pair_blocks(self.centers, q, reach):
            if blk.b_unique:
                obs[blk.ib] |= blk.hit
            else:
                np.logical_or.at(obs, blk.ib, blk.hit)
            if not gauss:
                continue
            if blk.ia is not cached_ia:
                # Row-side blocks of one sweep layer share their ia array: gather once.
                cached_ia = blk.ia
                per_c = [col[blk.ia] for col in cols]
            dx2, dy2 = blk.dx * blk.dx, blk.dy * blk.dy
            for k in (0, 1):
                hx_c, hy_c, o_c = per_c[3 * k : 3 * k + 3]
                w = hx_c * dx2
                w += hy_c * dy2
                np.negative(w, out=w)
                np.exp(w, out=w)
                w *= o_c
                w *= blk.hit
                if blk.b_unique:
                    acc[k][blk.ib] += w
                else:
                    acc[k] += np.bincount(blk.ib, w, minlength=m + 1).astype(np.float32)
        if gauss:
            ev = np.stack(acc, axis=1)
        if want_evidence and self.sigmas is None:
            ev[:m] = self._cell_evidence(q)
        return ev[:m], obs[:m]

    def _cell_evidence(self, q: F64) -> F32:
        """Sum of the evidences of the centres in each query's cell (Gaussian-free variants)."""
        s = self.cell_size
        kc = np.floor(self.centers.astype(np.float64) / s).astype(np.int64)
        kq = np.floor(q / s).astype(np.int64)
        keys, inv = np.unique(kc, axis=0, return_inverse=True)
        sums = np.zeros((len(keys), 2), np.float64)
        np.add.at(sums, inv.ravel(), self.evidence.astype(np.float64))
        # Lexicographic search on (kx, ky) via a structured view of the sorted unique keys.
        kt = np.dtype([("x", np.int64), ("y", np.int64)])
        sk = np.ascontiguousarray(keys).view(kt).ravel()
        qk = np.ascontiguousarray(kq).view(kt).ravel()
        pos = np.clip(np.searchsorted(sk, qk), 0, len(sk) - 1)
        found = sk[pos] == qk
        out = np.where(found[:, None], sums[pos], 0.0)
        return out.astype(np.float32)


@dataclass(frozen=True)
class _FastField:
    """A field's centre table and, per sorted centre, its Gaussian terms packed in one row:
    per class k, columns 3k .. 3k + 2 = nhx_k, nhy_k = -0.5 / sigma^2 along x / y and the
    evidence o_k."""

    table: CentreTable
    terms: PackedRows

    @staticmethod
    def build(f: EvidenceField) -> _FastField | None:
        table = CentreTable.build(f.centers, f.nu * (1.0 - BOUNDARY_TOL))
        if table is None:
            return None
        sig = np.ones((len(f), 4)) if f.sigmas is None else f.sigmas
        # As the block path, negated exactly; strictly negative, so that nh * inf (the
        # candidates that are no hit) is -inf, never NaN.
        nh = -half_inv_var(sig)
        e = f.evidence
        terms = np.stack([nh[:, 0], nh[:, 1], e[:, 0], nh[:, 2], nh[:, 3], e[:, 1]], axis=1)
        return _FastField(table, PackedRows(terms[table.order]))

    def sums(self, qp: QueryPairs, dx2: F32, dy2: F32) -> tuple[F32, F32]:
        """Float32[Q] evidence of both classes at the chunk's queries: sums over the pairs.

        dx2 must be +inf at the candidates that are no hit: their exponent is then -inf (nhx
        < 0), their weight exactly 0, so no hit mask is applied per class."""
        t = self.terms.take(qp.centre).T  # [W, R]: one strided pass, then contiguous rows
        t = np.ascontiguousarray(t[:6])
        out = []
        with np.errstate(over="ignore"):  # absurd sigmas: nh * dx2 -> -inf, weight 0
            for k in (0, 1):
                w = t[3 * k] * dx2
                w += t[3 * k + 1] * dy2
                np.exp(w, out=w)
                w *= t[3 * k + 2]
                out.append(np.add.reduceat(w, qp.start))
        return out[0], out[1]


def _fast_sweep(
    table: CentreTable, fields: list[tuple[_FastField, F32]], q: F64, obs: NDArray[np.bool_]
) -> None:
    """One pass over the pairs of queries q float64[M, 2] with `table`: obs bool[M] and, for
    every (field, out float32[M, 2]) whose centres are the table's, its evidence into out."""
    for qp in table.pairs(q):
        obs[qp.query] = np.logical_or.reduceat(qp.hit, qp.start)
        if fields:
            dx2, dy2 = qp.dx * qp.dx, qp.dy * qp.dy
            np.copyto(dx2, np.float32(np.inf), where=~qp.hit)
            for fast, out in fields:
                out[qp.query, 0], out[qp.query, 1] = fast.sums(qp, dx2, dy2)


def draw_observed_shared(
    fields: Sequence[EvidenceField], query_xy: NDArray[np.floating]
) -> list[tuple[F32, NDArray[np.bool_]]]:
    """draw_observed of every field at the same queries float[M, 2], each (evidence
    float32[M, 2], observed bool[M]) exactly as field.draw_observed gives it.

    Gaussian fields with equal centres and nu (the road and object layers of one prediction)
    share one neighbour search; any other mix is drawn field by field.
    """
    q = np.asarray(query_xy, np.float64).reshape(-1, 2)
    if not fields:
        return []
    f0 = fields[0]
    fasts = [f._fast if f.sigmas is not None else None for f in fields]
    shared = (
        len(q) > 0
        and len(f0) > 0
        and all(
            fast is not None and f.nu == f0.nu and np.array_equal(f.centers, f0.centers)
            for f, fast in zip(fields, fasts, strict=True)
        )
    )
    if not shared or len(fields) == 1:
        return [f.draw_observed(q) for f in fields]
    outs = [np.zeros((len(q), 2), np.float32) for _ in fields]
    obs = np.zeros(len(q), np.bool_)
    fast0 = fasts[0]
    assert fast0 is not None
    pairs = [(fast, out) for fast, out in zip(fasts, outs, strict=True) if fast is not None]
    _fast_sweep(fast0.table, pairs, q, obs)
    return [(out, obs.copy()) for out in outs]


def draw_in_frame(
    field: EvidenceField, query_xy: NDArray[np.floating], t_field_from_query: F64
) -> tuple[F32, NDArray[np.bool_]]:
    """Evidence float32[M, 2] and observed bool[M] of `field` at points query_xy float[M, 2]
    given in another frame; t_field_from_query: float64[4, 4] rigid transform.

    The queries are moved into the field's frame (yaw and xy translation only, as for BEV
    boxes) and the field is evaluated there, which is exact. A `transformed` field is
    deliberately not offered: an axis-aligned Gaussian rotated by an angle other than a
    multiple of 90 deg has a full covariance that the field cannot represent.
    """
    t = np.asarray(t_field_from_query, np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"draw_in_frame: t_field_from_query must be 4x4, got {t.shape}")
    yaw = np.arctan2(t[1, 0], t[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    q = np.asarray(query_xy, np.float64).reshape(-1, 2)
    moved = q @ np.array([[c, s], [-s, c]]) + t[:2, 3]
    return field.draw_observed(moved)


def rasterize_shared(
    fields: Sequence[EvidenceField], grid: GridSpec
) -> list[tuple[NDArray[np.uint32], F32]]:
    """EvidenceField.rasterize of every field on `grid`. Gaussian fields whose centres sit on
    the grid's cell centres (a CAV's own map) are summed by dense stencils (lattice.py);
    others share one neighbour search (draw_observed_shared)."""
    from gevbev_core.evidential.lattice import rasterize_on_lattice  # imports this module

    on_lattice = rasterize_on_lattice(fields, grid)
    if on_lattice is not None:
        return on_lattice
    out = []
    for ev, obs in draw_observed_shared(fields, grid.cell_centers()):
        idx = np.flatnonzero(obs)
        out.append((idx.astype(np.uint32), ev[idx]))
    return out
