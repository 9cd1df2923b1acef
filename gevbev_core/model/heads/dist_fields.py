"""Inference fields of the distribution head: EvidenceField per sample, SoftmaxField for bev."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from gevbev_core.data.types import GridSpec
from gevbev_core.evidential.dirichlet import entropy_uncertainty
from gevbev_core.evidential.field import CELL_DEFAULT, NU_DEFAULT, EvidenceField

__all__ = ["SoftmaxField", "evidence_fields", "softmax_fields"]

F32 = NDArray[np.float32]


@dataclass(frozen=True)
class SoftmaxField:
    """Softmax BEV map of the `bev` ablation for one CAV layer in `frame_id`.

    centers: float32[N, 2] (m), at most one per cell; probs: float32[N, 2] = (p_fg, p_bg),
    rows summing to 1. Like EvidenceField(sigmas=None), values live on cells of `cell_size`
    anchored at the frame origin: a query takes the probabilities of the centre in its cell
    and the uncertainty u = normalised entropy of them (entropy_uncertainty, in [0, 1]); a
    query whose cell holds no centre gets p = (0.5, 0.5), u = 1, as zero evidence would. A
    point is observed when a centre lies strictly within nu (EvidenceField's rule), so masks,
    observed-IoU and calibration bins treat the three variants alike.
    """

    centers: F32
    probs: F32
    frame_id: str
    nu: float = NU_DEFAULT
    cell_size: float = CELL_DEFAULT
    _cells: EvidenceField = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        p = np.ascontiguousarray(self.probs, np.float32)
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"SoftmaxField.probs must be [N, 2], got {p.shape}")
        if not (np.isfinite(p).all() and (p >= 0).all() and (p <= 1).all()):
            raise ValueError("SoftmaxField.probs must be finite and in [0, 1] (apply softmax)")
        if len(p) and not np.allclose(p.sum(axis=1), 1.0, atol=1e-4):
            raise ValueError("SoftmaxField.probs rows must sum to 1 (apply softmax)")
        # The cell lookup and the observed rule are EvidenceField's, on the probabilities.
        cells = EvidenceField(self.centers, p, None, self.frame_id, self.nu, self.cell_size)
        object.__setattr__(self, "centers", cells.centers)
        object.__setattr__(self, "probs", cells.evidence)
        object.__setattr__(self, "_cells", cells)

    def __len__(self) -> int:
        return int(self.centers.shape[0])

    @staticmethod
    def empty(frame_id: str, *, nu: float = NU_DEFAULT) -> SoftmaxField:
        z2 = np.zeros((0, 2), np.float32)
        return SoftmaxField(z2, z2.copy(), frame_id, nu)

    def draw(self, query_xy: NDArray[np.floating]) -> tuple[F32, F32]:
        """Probabilities float32[M, 2] and uncertainty float32[M] at query points float[M, 2]."""
        p, u, _ = self.draw_observed(query_xy)
        return p, u

    def observed(self, query_xy: NDArray[np.floating]) -> NDArray[np.bool_]:
        """Bool[M]: a centre lies strictly within nu of the query point."""
        return self._cells.observed(query_xy)

    def draw_observed(self, query_xy: NDArray[np.floating]) -> tuple[F32, F32, NDArray[np.bool_]]:
        """Probabilities float32[M, 2], uncertainty float32[M] and observed bool[M]."""
        summed, obs = self._cells.draw_observed(query_xy)
        # A centre's probabilities sum to 1; an empty cell sums to 0.
        found = summed.sum(axis=1) > 0.5
        p = np.where(found[:, None], summed, np.float32(0.5)).astype(np.float32)
        u = np.where(found, entropy_uncertainty(p), np.float32(1.0)).astype(np.float32)
        return p, u, obs

    def rasterize(self, grid: GridSpec) -> tuple[NDArray[np.uint32], F32, F32]:
        """Observed cells of `grid` (row-major index uint32[M], increasing), their
        probabilities float32[M, 2] and uncertainty float32[M] at the cell centres."""
        p, u, obs = self.draw_observed(grid.cell_centers())
        idx = np.flatnonzero(obs)
        return idx.astype(np.uint32), p[idx], u[idx]


def _per_sample(batch: Tensor, n: int) -> list[NDArray[np.intp]]:
    b = batch.detach().cpu().numpy()
    return [np.flatnonzero(b == i) for i in range(n)]


def _np32(t: Tensor) -> F32:
    return np.ascontiguousarray(t.detach().cpu().to(torch.float32).numpy())


def evidence_fields(
    centers: Tensor,
    batch: Tensor,
    evidence: Tensor,
    sigmas: Tensor | None,
    frame_ids: Sequence[str],
    *,
    nu: float,
    cell_size: float,
) -> list[EvidenceField]:
    """One EvidenceField per sample (len(frame_ids) samples) of per-centre head outputs.

    centers: float[N, 2]; batch: int64[N]; evidence: float[N, 2] >= 0; sigmas: float[N, 4]
    or None (evibev: evidence on the cells only).
    """
    c, e = _np32(centers), _np32(evidence)
    s = None if sigmas is None else _np32(sigmas)
    out = []
    for i, rows in enumerate(_per_sample(batch, len(frame_ids))):
        out.append(
            EvidenceField(
                c[rows], e[rows], None if s is None else s[rows], frame_ids[i], nu, cell_size
            )
        )
    return out


def softmax_fields(
    centers: Tensor,
    batch: Tensor,
    logits: Tensor,
    frame_ids: Sequence[str],
    *,
    nu: float,
    cell_size: float,
) -> list[SoftmaxField]:
    """One SoftmaxField per sample of per-centre (fg, bg) logits float[N, 2]."""
    c = _np32(centers)
    p = _np32(torch.softmax(logits.detach().to(torch.float64), dim=1))
    return [
        SoftmaxField(c[rows], p[rows], frame_ids[i], nu, cell_size)
        for i, rows in enumerate(_per_sample(batch, len(frame_ids)))
    ]
