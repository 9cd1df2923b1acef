"""Differentiable evidence drawing in torch, for training through the evidence field."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from gevbev_core.evidential.field import BOUNDARY_TOL, CELL_DEFAULT, NU_DEFAULT
from gevbev_core.evidential.neighbours import neighbour_pairs

__all__ = ["cell_evidence_torch", "draw_evidence_torch", "field_pairs"]

# Pairs per chunk in forward and backward: bounds the temporaries to a few tens of MB.
_CHUNK = 500_000


def field_pairs(centers: Tensor, query: Tensor, nu: float = NU_DEFAULT) -> tuple[Tensor, Tensor]:
    """Int64[P] centre and query indices of all pairs closer than nu (no gradient).

    The same neighbour search and boundary rule as EvidenceField.draw. Compute once and pass
    to draw_evidence_torch when the same centres and queries are drawn more than once.
    """
    ia, ib = neighbour_pairs(
        centers.detach().cpu().numpy().astype(np.float64),
        query.detach().cpu().numpy().astype(np.float64),
        nu * (1.0 - BOUNDARY_TOL),
    )
    dev = centers.device
    return torch.from_numpy(ia.astype(np.int64)).to(dev), torch.from_numpy(ib.astype(np.int64)).to(
        dev
    )


class _GaussEvidence(torch.autograd.Function):
    """e[q, k] = sum_p o[c_p, k] * exp(-0.5 * ((dx_p / sx[c_p, k])^2 + (dy_p / sy[c_p, k])^2)).

    Forward and backward run over chunks of pairs and keep only the pair offsets, so memory
    grows with 32 bytes per pair rather than with every intermediate of autograd.
    """

    @staticmethod
    def forward(  # noqa: PLR0917 (signature imposed by torch.autograd.Function)
        ctx: Any, evidence: Tensor, sigmas: Tensor, dxy: Tensor, ia: Tensor, ib: Tensor, m: int
    ) -> Tensor:
        out = evidence.new_zeros((m, 2))
        for s in range(0, ia.numel(), _CHUNK):
            c, q, d = ia[s : s + _CHUNK], ib[s : s + _CHUNK], dxy[s : s + _CHUNK]
            g = _kernel(sigmas.index_select(0, c), d)
            out.index_add_(0, q, evidence.index_select(0, c) * g)
        ctx.save_for_backward(evidence, sigmas, dxy, ia, ib)
        return out

    @staticmethod
    def backward(ctx: Any, *grads: Tensor) -> tuple[Tensor | None, ...]:
        (grad_out,) = grads
        evidence, sigmas, dxy, ia, ib = ctx.saved_tensors
        grad_e = torch.zeros_like(evidence)
        grad_s = torch.zeros_like(sigmas)
        for s in range(0, ia.numel(), _CHUNK):
            c, q, d = ia[s : s + _CHUNK], ib[s : s + _CHUNK], dxy[s : s + _CHUNK]
            sig = sigmas.index_select(0, c)  # [P, 4] = sx_fg, sy_fg, sx_bg, sy_bg
            g = _kernel(sig, d)  # [P, 2]
            go = grad_out.index_select(0, q)  # [P, 2]
            grad_e.index_add_(0, c, go * g)
            # d/d sigma of o * exp(-0.5 * (d / sigma)^2) is o * exp(...) * d^2 / sigma^3.
            gw = (go * g * evidence.index_select(0, c)).repeat_interleave(2, dim=1)  # [P, 4]
            d2 = (d * d).repeat(1, 2)  # [P, 4] = dx2, dy2, dx2, dy2
            grad_s.index_add_(0, c, gw * d2 / sig**3)
        return grad_e, grad_s, None, None, None, None


def _kernel(sig: Tensor, d: Tensor) -> Tensor:
    """Float[P, 2] Gaussian weights of offsets d [P, 2] under sigmas sig [P, 4]."""
    zx = d[:, :1] / sig[:, 0::2]
    zy = d[:, 1:] / sig[:, 1::2]
    return torch.exp(-0.5 * (zx * zx + zy * zy))


def draw_evidence_torch(
    centers: Tensor,
    evidence: Tensor,
    sigmas: Tensor,
    query: Tensor,
    nu: float = NU_DEFAULT,
    *,
    pairs: tuple[Tensor, Tensor] | None = None,
) -> Tensor:
    """Evidence float[M, 2] at query float[M, 2], differentiable w.r.t. evidence and sigmas.

    centers: float[N, 2] (m, no gradient), evidence: float[N, 2] = (o_fg, o_bg) >= 0,
    sigmas: float[N, 4] = (sx_fg, sy_fg, sx_bg, sy_bg) > 0 with sigma_0 added. Same values as
    EvidenceField(centers, evidence, sigmas).draw(query). pairs: from field_pairs, optional.
    """
    ia, ib = field_pairs(centers, query, nu) if pairs is None else pairs
    dxy = (query.detach().index_select(0, ib) - centers.detach().index_select(0, ia)).to(
        evidence.dtype
    )
    out: Tensor = _GaussEvidence.apply(  # type: ignore[no-untyped-call]
        evidence, sigmas, dxy, ia, ib, query.shape[0]
    )
    return out


def cell_evidence_torch(
    centers: Tensor, evidence: Tensor, query: Tensor, cell_size: float = CELL_DEFAULT
) -> Tensor:
    """Evidence float[M, 2] of the Gaussian-free variants: the sum of the evidences of the
    centres in the query's cell (cells of cell_size anchored at the origin), differentiable
    w.r.t. evidence; matches EvidenceField(..., sigmas=None).draw."""
    c = centers.detach().cpu().numpy().astype(np.float64)
    q = query.detach().cpu().numpy().astype(np.float64)
    ia, ib = neighbour_pairs(c, q, cell_size * 1.5)
    same = (np.floor(c[ia] / cell_size) == np.floor(q[ib] / cell_size)).all(axis=1)
    dev = evidence.device
    ia_t = torch.from_numpy(ia[same].astype(np.int64)).to(dev)
    ib_t = torch.from_numpy(ib[same].astype(np.int64)).to(dev)
    out = evidence.new_zeros((query.shape[0], 2))
    return out.index_add(0, ib_t, evidence[ia_t])
