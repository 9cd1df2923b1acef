"""Fixed-radius neighbour pairs between two 2D point sets, by a sweep over a hashed cell grid."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["PairBlock", "neighbour_pairs", "pair_blocks"]

Ip = NDArray[np.intp]
F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

# A dense cell table larger than this (cells x slots) is not built; the flat path runs instead.
_MAX_TABLE = 8_000_000
# Candidate pairs per block of the flat path: bounds its memory (about 40 bytes per pair).
_FLAT_CHUNK = 1_000_000
# One block costs about as much Python/numpy call overhead as this many pair evaluations.
_BLOCK_OVERHEAD = 4_000


@dataclass(frozen=True)
class PairBlock:
    """Candidate pairs (a[ia], b[ib]) with offset b - a = (dx, dy); hit: |b - a| < radius.

    ia, ib: intp[R]; an index equal to len(a) / len(b) is a dummy (never a hit).
    dx, dy: float32[R] (inf for dummies). b_unique: the real indices in ib are distinct within
    the block, so `out[ib] += w` accumulates correctly (dummies collide harmlessly in a spare
    slot); when False, accumulate with np.bincount / np.add.at.
    """

    ia: Ip
    ib: Ip
    dx: F32
    dy: F32
    hit: NDArray[np.bool_]
    b_unique: bool


def stencil(radius: float, cell: float) -> NDArray[np.int64]:
    """Int64[S, 2] cell offsets (i, j) whose cell can hold a point closer than radius to some
    point of cell (0, 0)."""
    r = int(np.ceil(radius / cell))
    i = np.arange(-r, r + 1)
    gi, gj = (g.ravel() for g in np.meshgrid(i, i, indexing="ij"))
    gap = (np.maximum(np.abs(gi) - 1, 0) ** 2 + np.maximum(np.abs(gj) - 1, 0) ** 2) * cell**2
    keep = gap < radius**2
    return np.stack([gi[keep], gj[keep]], axis=1)


@dataclass(frozen=True)
class _Cells:
    """Points binned on cells of size `cell`: integer cell (kx, ky) and offset inside it."""

    kx: NDArray[np.int64]
    ky: NDArray[np.int64]
    fx: F32
    fy: F32

    @staticmethod
    def of(xy: F64, cell: float) -> _Cells:
        k = np.floor(xy / cell)
        f = (xy - k * cell).astype(np.float32)
        ki = k.astype(np.int64)
        return _Cells(ki[:, 0], ki[:, 1], f[:, 0], f[:, 1])


def _rank_in_cell(lin: NDArray[np.int64], n_cells: int) -> tuple[Ip, int]:
    """Rank of each point among the points of its cell (0, 1, ...) and the maximum count."""
    if lin.size == 0:
        return np.zeros(0, np.intp), 0
    counts = np.bincount(lin, minlength=n_cells)
    order = np.argsort(lin, kind="stable")
    starts = np.cumsum(counts) - counts
    rank = np.empty(lin.size, np.intp)
    rank[order] = np.arange(lin.size) - starts[lin[order]]
    return rank, int(counts.max())


def _sweep_cost(n_rows: int, table: _Cells, rows: _Cells, radius: float, cell: float) -> float:
    """Estimated cost of a sweep with `table` hashed densely; inf if the table is too big."""
    pad = 2 * int(np.ceil(radius / cell))
    w = int(table.kx.max() - table.kx.min()) + 1 + 2 * pad
    h = int(table.ky.max() - table.ky.min()) + 1 + 2 * pad
    if w * h > _MAX_TABLE:
        return float("inf")
    lin = (table.kx - table.kx.min()) * h + (table.ky - table.ky.min())
    k_table = int(np.bincount(lin).max())
    if w * h * k_table > _MAX_TABLE:
        return float("inf")
    s = len(stencil(radius, cell))
    return float(s * k_table * (n_rows + _BLOCK_OVERHEAD))


def pair_blocks(
    a_xy: NDArray[np.floating], b_xy: NDArray[np.floating], radius: float
) -> Iterator[PairBlock]:
    """Blocks of candidate pairs covering every (i, j) with |b_j - a_i| < radius exactly once.

    a_xy: float[Na, 2], b_xy: float[Nb, 2] in the same frame (m). Picks the cheaper side to hash
    and a cell size among radius/5 and radius/2, or a flat expansion when neither fits memory.
    """
    a = np.asarray(a_xy, np.float64).reshape(-1, 2)
    b = np.asarray(b_xy, np.float64).reshape(-1, 2)
    if len(a) == 0 or len(b) == 0:
        return
    best: tuple[float, float, bool] = (float("inf"), 0.0, False)
    for cell in (radius / 5.0, radius / 2.0):
        ca, cb = _Cells.of(a, cell), _Cells.of(b, cell)
        # rows = b: no layering needed, b indices are distinct within a block by construction.
        best = min(best, (_sweep_cost(len(b), ca, cb, radius, cell), cell, True))
        # rows = a: a is layered by rank in its cell; cost grows with that occupancy too.
        lin_a = (ca.kx - ca.kx.min()) * (int(ca.ky.max() - ca.ky.min()) + 1) + ca.ky - ca.ky.min()
        k_rows = int(np.bincount(lin_a).max())
        cost = _sweep_cost(len(a), cb, ca, radius, cell) * (1.0 + 0.2 * (k_rows - 1))
        best = min(best, (cost, cell, False))
    cost, cell, rows_are_b = best
    if not np.isfinite(cost):
        yield from _flat_blocks(a, b, radius)
    elif rows_are_b:
        yield from _sweep(b, a, radius, cell, rows_are_b=True)
    else:
        yield from _sweep(a, b, radius, cell, rows_are_b=False)


def _sweep(
    rows_xy: F64, table_xy: F64, radius: float, cell: float, *, rows_are_b: bool
) -> Iterator[PairBlock]:
    rows, table = _Cells.of(rows_xy, cell), _Cells.of(table_xy, cell)
    offsets = stencil(radius, cell)
    pad = 2 * int(np.ceil(radius / cell))
    x0, y0 = int(table.kx.min()) - pad, int(table.ky.min()) - pad
    w = int(table.kx.max()) + pad - x0 + 1
    h = int(table.ky.max()) + pad - y0 + 1
    lin_t = (table.kx - x0) * h + (table.ky - y0)
    rank_t, k_table = _rank_in_cell(lin_t, w * h)
    n_t = len(table_xy)
    # Dense slot table; empty slots point at a dummy point n_t whose offsets are inf.
    slots = np.full((w * h, k_table), n_t, np.intp)
    slots[lin_t, rank_t] = np.arange(n_t)
    fx_t = np.append(table.fx, np.float32(np.inf))
    fy_t = np.append(table.fy, np.float32(np.inf))
    # Rows farther than the stencil reach from every table cell never hit: drop them.
    near = (
        (rows.kx >= x0 + pad // 2)
        & (rows.kx < x0 + w - pad // 2)
        & (rows.ky >= y0 + pad // 2)
        & (rows.ky < y0 + h - pad // 2)
    )
    idx_r = np.flatnonzero(near)
    base = (rows.kx[idx_r] - x0) * h + (rows.ky[idx_r] - y0)
    if rows_are_b:
        layers = [np.arange(idx_r.size)]
    else:
        rank_r, k_rows = _rank_in_cell(base, w * h)
        order = np.argsort(rank_r, kind="stable")
        bounds = np.searchsorted(rank_r[order], np.arange(k_rows + 1))
        layers = [order[bounds[k] : bounds[k + 1]] for k in range(k_rows)]
    for layer in layers:
        ir, lb = idx_r[layer], base[layer]
        fxr, fyr = rows.fx[ir], rows.fy[ir]
        for oi, oj in offsets:
            lo = lb + (oi * h + oj)
            # Offsets go table - row; the sign of (dx, dy) is flipped below when rows are b.
            ox, oy = np.float32(oi * cell), np.float32(oj * cell)
            for k in range(k_table):
                it = slots[lo, k]
                dx = fx_t[it] - fxr + ox
                dy = fy_t[it] - fyr + oy
                hit = dx * dx + dy * dy < radius**2
                if rows_are_b:
                    yield PairBlock(it, ir, -dx, -dy, hit, True)
                else:
                    yield PairBlock(ir, it, dx, dy, hit, True)


def _flat_blocks(a: F64, b: F64, radius: float) -> Iterator[PairBlock]:
    """Sorted-cell-key expansion (cell = radius, 3 x 3 cells) in bounded chunks of b."""
    ka = np.floor(a / radius).astype(np.int64)
    kb = np.floor(b / radius).astype(np.int64)
    lo = np.minimum(ka.min(0), kb.min(0)) - 1
    span = int(max(ka[:, 1].max(), kb[:, 1].max()) - lo[1]) + 2
    key_a = (ka[:, 0] - lo[0]) * span + (ka[:, 1] - lo[1])
    key_b = (kb[:, 0] - lo[0]) * span + (kb[:, 1] - lo[1])
    order = np.argsort(key_a, kind="stable")
    uniq, start, count = np.unique(key_a[order], return_index=True, return_counts=True)
    st = np.zeros((len(b), 9), np.int64)
    cnt = np.zeros((len(b), 9), np.int64)
    for o, (i, j) in enumerate((i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)):
        nk = key_b + i * span + j
        pos = np.clip(np.searchsorted(uniq, nk), 0, len(uniq) - 1)
        found = uniq[pos] == nk
        st[:, o] = start[pos]
        cnt[:, o] = np.where(found, count[pos], 0)
    per_b = cnt.sum(1)
    cum = np.cumsum(per_b)
    first = 0
    while first < len(b):
        last = max(int(np.searchsorted(cum, cum[first] - per_b[first] + _FLAT_CHUNK)), first + 1)
        last = min(last, len(b))
        c = cnt[first:last].ravel()
        s = st[first:last].ravel()
        total = int(c.sum())
        if total:
            ends = np.cumsum(c)
            pos_sorted = np.arange(total) + np.repeat(s - (ends - c), c)
            ia = order[pos_sorted].astype(np.intp)
            ib = np.repeat(np.arange(first, last, dtype=np.intp), per_b[first:last])
            d = b[ib] - a[ia]
            dx, dy = d[:, 0].astype(np.float32), d[:, 1].astype(np.float32)
            hit = d[:, 0] ** 2 + d[:, 1] ** 2 < radius**2
            yield PairBlock(ia, ib, dx, dy, hit, False)
        first = last


def neighbour_pairs(
    a_xy: NDArray[np.floating], b_xy: NDArray[np.floating], radius: float
) -> tuple[Ip, Ip]:
    """All (i, j) with |b_j - a_i| < radius: intp[P] indices into a and into b (no order)."""
    ias: list[Ip] = [np.zeros(0, np.intp)]
    ibs: list[Ip] = [np.zeros(0, np.intp)]
    for blk in pair_blocks(a_xy, b_xy, radius):
        sel = np.flatnonzero(blk.hit)
        ias.append(blk.ia[sel])
        ibs.append(blk.ib[sel])
    return np.concatenate(ias), np.concatenate(ibs)


@dataclass(frozen=True)
class QueryPairs:
    """Candidate pairs of a run of queries against a CentreTable, grouped by query.

    query: intp[Q] query indices (increasing), each with at least one candidate; start:
    intp[Q] index of each query's first candidate (start[0] == 0). Per candidate R: centre:
    intp[R] index into the table's sorted centres (CentreTable.order maps it back); dx, dy:
    float32[R] centre - query offset (m, differences taken in float64); hit: bool[R],
    dx^2 + dy^2 < radius^2.
    """

    query: Ip
    start: Ip
    centre: Ip
    dx: F32
    dy: F32
    hit: NDArray[np.bool_]


# Candidates per QueryPairs chunk: the chunk's arrays stay in the L2 cache.
_CHUNK = 1 << 15


class PackedRows:
    """Rows float32[N, P] gathered as one opaque item each (one copy per row, not P)."""

    def __init__(self, rows: NDArray[np.floating]) -> None:
        r = np.asarray(rows, np.float32)
        if r.ndim != 2:
            raise ValueError(f"PackedRows: rows must be [N, P], got {r.shape}")
        # Padded to a power-of-two row size: numpy copies those items fastest.
        width = 1 << int(np.ceil(np.log2(max(r.shape[1], 1))))
        padded = np.zeros((r.shape[0], width), np.float32)
        padded[:, : r.shape[1]] = r
        self.width = width
        self._items = padded.view(np.dtype((np.void, 4 * width))).reshape(-1)

    def __len__(self) -> int:
        return int(self._items.size)

    def take(self, index: Ip) -> F32:
        """Float32[R, W] rows at index intp[R]; W = self.width >= P, padding columns 0."""
        return np.take(self._items, index).view(np.float32).reshape(len(index), self.width)


class CentreTable:
    """Fixed point set hashed once for many fixed-radius queries (build it once per field).

    The centres are binned on cells of radius / 5 and sorted by cell (`order` maps sorted
    index -> input index); a dense prefix table gives, for every cell, where its centres
    start, so a query's candidates in one stencil row of cells are one contiguous run of
    sorted centres. Two tables of the same points are identical, so one table's pairs serve
    every point set with those positions (per-point data indexed by `QueryPairs.centre`).
    `build` gives None when the dense table would be too large (widely spread points): use
    pair_blocks then.
    """

    def __init__(
        self,
        *,
        order: Ip,
        xy: NDArray[np.complex128],
        first: NDArray[np.int64],
        near: NDArray[np.bool_],
        origin: tuple[int, int],
        shape: tuple[int, int],
        radius: float,
        cell: float,
    ) -> None:
        self.order, self.xy, self.first, self.near = order, xy, first, near
        self.origin, self.shape = origin, shape
        self.radius, self.cell = radius, cell
        offsets = stencil(radius, cell)
        self.reach = int(np.ceil(radius / cell))
        self.rows = np.arange(-self.reach, self.reach + 1)
        #: Half width m_i of stencil row i (cells (i, -m_i .. m_i)); the stencil is a disc.
        self.half = np.array([np.abs(offsets[offsets[:, 0] == i, 1]).max() for i in self.rows])

    def __len__(self) -> int:
        return int(self.xy.size)

    @staticmethod
    def build(xy: NDArray[np.floating], radius: float) -> CentreTable | None:
        """Table of points float[N, 2] (N may be 0) for queries within `radius` (m)."""
        p = np.asarray(xy, np.float64).reshape(-1, 2)
        cell = radius / 5.0
        reach = int(np.ceil(radius / cell))
        pad = 2 * reach
        ki = np.floor(p / cell).astype(np.int64)
        if len(p) == 0:
            x0 = y0 = 0
            w = h = 1
        else:
            x0, y0 = int(ki[:, 0].min()) - pad, int(ki[:, 1].min()) - pad
            w = int(ki[:, 0].max()) + pad - x0 + 1
            h = int(ki[:, 1].max()) + pad - y0 + 1
        if w * h > _MAX_TABLE:
            return None
        lin = (ki[:, 0] - x0) * h + (ki[:, 1] - y0)
        order = np.argsort(lin, kind="stable")
        counts = np.bincount(lin, minlength=w * h)
        first = np.zeros(w * h + 1, np.int64)
        np.cumsum(counts, out=first[1:])
        # near[cell]: some centre lies in the stencil around it (a query there may have pairs).
        occ = (counts > 0).reshape(w, h)
        near = np.zeros((w, h), np.bool_)
        for i, j in stencil(radius, cell):
            src = occ[max(i, 0) : w + min(i, 0), max(j, 0) : h + min(j, 0)]
            near[max(-i, 0) : w + min(-i, 0), max(-j, 0) : h + min(-j, 0)] |= src
        return CentreTable(
            order=order.astype(np.intp),
            xy=np.ascontiguousarray(p[order]).view(np.complex128).reshape(-1),
            first=first,
            near=near.reshape(-1),
            origin=(x0, y0),
            shape=(w, h),
            radius=radius,
            cell=cell,
        )

    def pairs(self, query_xy: NDArray[np.floating]) -> Iterator[QueryPairs]:
        """Chunks of candidate pairs covering every (centre, query) closer than radius once.

        query_xy: float[M, 2] in the centres' frame. Queries without any candidate are left
        out (they have no pair); the others appear in increasing order, each in one chunk.
        """
        q = np.asarray(query_xy, np.float64).reshape(-1, 2)
        if len(q) == 0 or len(self) == 0:
            return
        (x0, y0), (w, h) = self.origin, self.shape
        k = np.floor(q / self.cell).astype(np.int64)
        kx, ky = k[:, 0] - x0, k[:, 1] - y0
        # Only queries whose whole stencil lies inside the table can have pairs (pad = 2 reach).
        r = self.reach
        idx = np.flatnonzero((kx >= r) & (kx < w - r) & (ky >= r) & (ky < h - r))
        lin = np.take(kx, idx) * h + np.take(ky, idx)
        keep = np.flatnonzero(np.take(self.near, lin))
        idx, lin = np.take(idx, keep), np.take(lin, keep)
        if idx.size == 0:
            return
        # Per query and stencil row: one contiguous run [s, s + c) of sorted centres.
        lo = lin[:, None] + (self.rows * h - self.half)[None, :]
        s = np.take(self.first, lo)
        c = np.take(self.first, lo + (2 * self.half + 1)[None, :]) - s
        per_q = c.sum(axis=1)
        has = np.flatnonzero(per_q)
        idx, s, c, per_q = (np.take(x, has, axis=0) for x in (idx, s, c, per_q))
        qxy = np.ascontiguousarray(q[idx]).view(np.complex128).reshape(-1)
        cum = np.cumsum(per_q)
        r2 = self.radius**2
        first_q = 0
        while first_q < idx.size:
            base = int(cum[first_q] - per_q[first_q])
            last_q = int(np.searchsorted(cum, base + _CHUNK, side="right"))
            last_q = min(max(last_q, first_q + 1), idx.size)
            cc = c[first_q:last_q].reshape(-1)
            total = int(cum[last_q - 1]) - base
            centre = np.arange(total, dtype=np.intp)
            centre += np.repeat(s[first_q:last_q].reshape(-1) - (np.cumsum(cc) - cc), cc)
            per = per_q[first_q:last_q]
            d = np.take(self.xy, centre)
            d -= np.repeat(qxy[first_q:last_q], per)
            dx, dy = d.real.astype(np.float32), d.imag.astype(np.float32)
            d2 = dx * dx
            d2 += dy * dy
            start = np.zeros(last_q - first_q, np.intp)
            np.cumsum(per[:-1], out=start[1:])
            yield QueryPairs(idx[first_q:last_q], start, centre, dx, dy, d2 < r2)
            first_q = last_q
