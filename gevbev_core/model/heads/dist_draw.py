"""Training-time draws of the distribution head at continuous targets, per batch sample."""

from __future__ import annotations

import torch
from torch import Tensor

from gevbev_core.evidential.field_torch import draw_evidence_torch, field_pairs

__all__ = ["cell_rows", "gauss_draw"]


def gauss_draw(  # noqa: PLR0917 (parallel arrays of two point sets, as the call sites read)
    centers: Tensor,
    batch: Tensor,
    evidence: Tensor,
    sigmas: Tensor,
    query: Tensor,
    query_batch: Tensor,
    nu: float,
) -> tuple[Tensor, Tensor]:
    """Gaussian evidence at queries from the centres of the same sample, and who is reached.

    centers: float32[N, 2] (m), batch: int64[N], evidence: float[N, 2] >= 0, sigmas:
    float[N, 4] > 0; query: float[M, 2], query_batch: int64[M]. Returns evidence float[M, 2]
    (differentiable w.r.t. evidence and sigmas; per sample equal to EvidenceField.draw) and
    reached bool[M]: some centre of the sample lies strictly within nu.
    """
    m = int(query.shape[0])
    ias: list[Tensor] = [torch.zeros(0, dtype=torch.int64, device=centers.device)]
    ibs: list[Tensor] = [torch.zeros(0, dtype=torch.int64, device=centers.device)]
    if m and centers.shape[0]:
        # One neighbour search per sample (a handful per batch) so samples never mix.
        for b in torch.unique(query_batch).tolist():
            ci = torch.nonzero(batch == b).squeeze(1)
            qi = torch.nonzero(query_batch == b).squeeze(1)
            if ci.numel() == 0:
                continue
            ia, ib = field_pairs(centers.index_select(0, ci), query.index_select(0, qi), nu)
            ias.append(ci.index_select(0, ia))
            ibs.append(qi.index_select(0, ib))
    ia_all, ib_all = torch.cat(ias), torch.cat(ibs)
    drawn = draw_evidence_torch(centers, evidence, sigmas, query, nu, pairs=(ia_all, ib_all))
    reached = torch.bincount(ib_all, minlength=m) > 0
    return drawn, reached


def cell_rows(
    centers: Tensor, batch: Tensor, query: Tensor, query_batch: Tensor, cell_size: float
) -> Tensor:
    """Row of the centre in each query's cell, -1 where the cell holds none: int64[M].

    Cells are anchored at the frame origin, cell (i, j) = [i*s, (i+1)*s) x [j*s, (j+1)*s),
    computed in float64 exactly as EvidenceField(sigmas=None) does; queries only match centres
    of their own sample. centers: float[N, 2] with at most one centre per cell and sample;
    batch: int64[N]; query: float[M, 2]; query_batch: int64[M].
    """
    m = int(query.shape[0])
    out = torch.full((m,), -1, dtype=torch.int64, device=query.device)
    if m == 0 or centers.shape[0] == 0:
        return out
    kc = torch.floor(centers.detach().to(torch.float64) / cell_size).to(torch.int64)
    kq = torch.floor(query.detach().to(torch.float64) / cell_size)
    lo = kc.min(dim=0).values - 1
    hi = kc.max(dim=0).values + 1
    # Queries beyond the centres' extent cannot match: clamp them onto the empty border cells
    # (also keeps far-away coordinates from overflowing the linear key).
    kq = torch.maximum(torch.minimum(kq, hi.to(torch.float64)), lo.to(torch.float64))
    kq_i = kq.to(torch.int64)
    span = hi - lo + 1

    def key(b: Tensor, k: Tensor) -> Tensor:
        return (b * span[0] + (k[:, 0] - lo[0])) * span[1] + (k[:, 1] - lo[1])

    ckey = key(batch.to(torch.int64), kc)
    qkey = key(query_batch.to(torch.int64), kq_i)
    order = torch.argsort(ckey)
    sorted_key = ckey[order]
    pos = torch.searchsorted(sorted_key, qkey).clamp_(max=sorted_key.numel() - 1)
    found = sorted_key[pos] == qkey
    return torch.where(found, order[pos], out)
