"""Evidence maps of fields whose centres sit on the grid's own cell centres, by dense stencils.

A CAV's distribution head puts its centres on the 0.4 m cells of its own sensor frame, which are
the cells of its 0.4 m evidence map: every centre-to-cell offset is then a whole number of cells,
and the map is a sum of shifted dense images, one per offset (di, dj) of the disc |d| < nu:

    e_k[r, c] = sum over (di, dj) of  O_k * exp(nhx_k * (dj s)^2) * exp(nhy_k * (di s)^2)
                                      at the centre cell (r - di, c - dj),

with O_k the evidence, nhx_k / nhy_k = -0.5 / sigma^2 of the centre there (0 evidence where
there is no centre). That is the exact sum of EvidenceField.draw evaluated on whole arrays
instead of per pair; the Gaussian factors of each distinct |offset| along x and y (2 x 6 at
0.4 m cells and nu = 2 m) are computed once per centre.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from gevbev_core.data.types import GridSpec
from gevbev_core.evidential.field import BOUNDARY_TOL, EvidenceField, half_inv_var

__all__ = ["LATTICE_TOL", "rasterize_on_lattice"]

F32 = NDArray[np.float32]

#: Largest distance of a centre from a cell centre that still counts as "on the lattice", as a
#: fraction of the "within nu" margin nu * BOUNDARY_TOL: off by more, a pair the stencil puts
#: at exactly nu could lie inside nu for the pair path. float32 centres 50 m out are off the
#: lattice by <= 2e-6 m, well inside (the margin is 2e-5 m at nu = 2 m).
LATTICE_TOL = 0.5


def _lattice_cells(
    fields: Sequence[EvidenceField], grid: GridSpec, pad: int
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]] | None:
    """Padded (row, col) int64[N] of the centres shared by all fields and keep bool[N] (inside
    the padded grid), or None when the fields differ in centres or nu, lack sigmas, or a centre
    is off the grid's lattice or shares its cell with another."""
    f0 = fields[0]
    for f in fields:
        if f.sigmas is None or f.nu != f0.nu or not np.array_equal(f.centers, f0.centers):
            return None
    c = f0.centers.astype(np.float64)
    res = grid.resolution
    col = (c[:, 0] - grid.origin_x) / res - 0.5
    row = (c[:, 1] - grid.origin_y) / res - 0.5
    icol, irow = np.rint(col), np.rint(row)
    tol_cells = LATTICE_TOL * f0.nu * BOUNDARY_TOL / res
    if len(c) and max(np.abs(col - icol).max(), np.abs(row - irow).max()) > tol_cells:
        return None
    pr = irow.astype(np.int64) + pad
    pc = icol.astype(np.int64) + pad
    keep = (pr >= 0) & (pr < grid.height + 2 * pad) & (pc >= 0) & (pc < grid.width + 2 * pad)
    lin = pr[keep] * (grid.width + 2 * pad) + pc[keep]
    if len(lin) != len(np.unique(lin)):
        return None
    return pr, pc, keep


def rasterize_on_lattice(
    fields: Sequence[EvidenceField], grid: GridSpec
) -> list[tuple[NDArray[np.uint32], F32]] | None:
    """rasterize_shared of Gaussian fields with equal centres on the cell centres of `grid`:
    per field, the observed cells' row-major index uint32[M] (increasing) and their evidence
    float32[M, 2], equal to EvidenceField.rasterize up to float rounding. None when the fields
    do not qualify (see _lattice_cells): the caller then takes the pair path."""
    if not fields:
        return []
    nu = fields[0].nu
    res = grid.resolution
    reach = nu * (1.0 - BOUNDARY_TOL)  # as the centre table: |d| < reach counts
    pad = int(np.ceil(nu / res))
    cells = _lattice_cells(fields, grid, pad)
    if cells is None:
        return None
    pr, pc, keep = cells
    h, w = grid.height, grid.width
    shape = (h + 2 * pad, w + 2 * pad)
    steps = np.arange(-pad, pad + 1)
    offsets = [
        (int(di), int(dj))
        for di in steps
        for dj in steps
        if (di * di + dj * dj) * res * res < reach * reach
    ]
    occupied = np.zeros(shape, np.bool_)
    rows, cols = pr[keep], pc[keep]
    occupied[rows, cols] = True
    observed = np.zeros((h, w), np.bool_)
    for di, dj in offsets:
        observed |= occupied[pad - di : pad - di + h, pad - dj : pad - dj + w]
    idx = np.flatnonzero(observed)
    d2 = (np.arange(pad + 1, dtype=np.float32) * np.float32(res)) ** 2  # by |offset|
    out = []
    for f in fields:
        assert f.sigmas is not None
        nh = -half_inv_var(f.sigmas[keep])  # as the pair path
        ev = np.zeros((h * w, 2), np.float32)
        for k in (0, 1):
            # Dense images per distinct offset along each axis: evidence x Gaussian factor
            # along x (ogx[|dj|]) and the factor along y (gy[|di|]), at the centres' cells.
            ogx = np.zeros((len(d2), *shape), np.float32)
            gy = np.zeros((len(d2), *shape), np.float32)
            e_k = f.evidence[keep, k]
            with np.errstate(over="ignore"):  # nh * d2 -> -inf for absurd sigmas: weight 0
                for j, d in enumerate(d2):
                    ogx[j][rows, cols] = e_k * np.exp(nh[:, 2 * k] * d)
                    gy[j][rows, cols] = np.exp(nh[:, 2 * k + 1] * d)
            acc = np.zeros((h, w), np.float32)
            tmp = np.empty((h, w), np.float32)
            for di, dj in offsets:
                src = (slice(pad - di, pad - di + h), slice(pad - dj, pad - dj + w))
                np.multiply(ogx[abs(dj)][src], gy[abs(di)][src], out=tmp)
                acc += tmp
            ev[:, k] = acc.ravel()
        out.append((idx.astype(np.uint32), ev[idx]))
    return out
