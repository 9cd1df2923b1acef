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
#: Below this exponent a Gaussian weight is set to 0 (in float64 too): its float32 exp is at
#: or near the subnormal range (exp(-87) = 1.65e-38; subnormal below -87.34, 0 below -103.3),
#: where torch's vectorized exp takes a ~30x slower path (far pairs of small sigmas).
_EXP_FLOOR = -87.0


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
    """e[q, k] = sum_p o[c_p, k] * exp(dx_p^2 * ax[c_p, k] + dy_p^2 * ay[c_p, k]), with
    a = -0.5 / sigma^2 per centre (the paper's exp(-0.5 * ((dx / sx)^2 + (dy / sy)^2))).

    Channel-major: every per-pair quantity is a contiguous row of P floats (torch's kernels
    are several times slower on [P, 2] columns), gathered from and scattered into per-centre
    rows one channel at a time. The Gaussian weights g [2, P] are kept for the backward,
    which maps a's gradient onto sigma per centre (da / dsigma = sigma^-3). Both run over
    chunks of pairs. d2: float[2, P] = (dx^2, dy^2).
    """

    @staticmethod
    def forward(  # noqa: PLR0917 (signature imposed by torch.autograd.Function)
        ctx: Any, evidence: Tensor, sigmas: Tensor, d2: Tensor, ia: Tensor, ib: Tensor, m: int
    ) -> Tensor:
        o = evidence.t().contiguous()  # [2, N]: o_fg, o_bg
        a = (-0.5 / (sigmas * sigmas)).t().contiguous()  # [4, N]: ax_fg, ay_fg, ax_bg, ay_bg
        out = evidence.new_zeros((2, m))
        g = evidence.new_empty((2, ia.numel()))
        for s in range(0, ia.numel(), _CHUNK):
            c, q = ia[s : s + _CHUNK], ib[s : s + _CHUNK]
            dx2, dy2 = d2[0, s : s + _CHUNK], d2[1, s : s + _CHUNK]
            for k in range(2):
                gk = torch.addcmul(
                    dx2 * a[2 * k].index_select(0, c), dy2, a[2 * k + 1].index_select(0, c)
                )
                low = gk < _EXP_FLOOR
                torch.exp(gk.clamp_min_(_EXP_FLOOR), out=g[k, s : s + _CHUNK])
                g[k, s : s + _CHUNK].masked_fill_(low, 0.0)
                out[k].index_add_(0, q, o[k].index_select(0, c) * g[k, s : s + _CHUNK])
        ctx.save_for_backward(o, sigmas, d2, g, ia, ib)
        return out.t().contiguous()

    @staticmethod
    def backward(ctx: Any, *grads: Tensor) -> tuple[Tensor | None, ...]:
        (grad_out,) = grads
        o, sigmas, d2, g, ia, ib = ctx.saved_tensors
        go = grad_out.t().contiguous()  # [2, M]
        grad_o = torch.zeros_like(o)  # [2, N]
        grad_a = o.new_zeros((4, o.shape[1]))  # [4, N], rows as a's
        for s in range(0, ia.numel(), _CHUNK):
            c, q = ia[s : s + _CHUNK], ib[s : s + _CHUNK]
            dx2, dy2 = d2[0, s : s + _CHUNK], d2[1, s : s + _CHUNK]
            for k in range(2):
                w = go[k].index_select(0, q) * g[k, s : s + _CHUNK]  # d out / d o, per pair
                grad_o[k].index_add_(0, c, w)
                v = w * o[k].index_select(0, c)  # d out / d exponent
                grad_a[2 * k].index_add_(0, c, v * dx2)
                grad_a[2 * k + 1].index_add_(0, c, v * dy2)
        grad_s = grad_a.t() / (sigmas * sigmas * sigmas)
        return grad_o.t().contiguous(), grad_s, None, None, None, None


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
    # (dx^2, dy^2) as rows [2, P], one coordinate at a time (row gathers of 2 floats are slow)
    qt, ct = query.detach().t().contiguous(), centers.detach().t().contiguous()
    d = torch.stack([qt[i].index_select(0, ib) - ct[i].index_select(0, ia) for i in range(2)])
    d = d.to(evidence.dtype)
    out: Tensor = _GaussEvidence.apply(  # type: ignore[no-untyped-call]
        evidence, sigmas, d * d, ia, ib, query.shape[0]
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
