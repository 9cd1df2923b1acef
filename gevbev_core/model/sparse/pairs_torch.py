"""Index pairs of a sparse conv from torch ops alone, on the coordinates' own device.

spconv's PyPI wheel builds pairs on the CPU only, one call at a time under the GIL: at batch 8
a training step on a GPU would wait ~1-1.5 s for them (one-off timing). These are the same
pairs from sort, searchsorted (sites.lookup_sites) and unique, which run on CUDA; on the CPU
spconv's hash tables are faster and stay in use (conv.get_indice_pairs chooses).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
from torch import Tensor

from gevbev_core.model.sparse.sites import lookup_sites, site_keys, sites_of_keys

__all__ = ["torch_indice_pairs"]


def torch_indice_pairs(
    coords: Tensor,
    spatial_shape: Sequence[int],
    out_shape: Sequence[int],
    *,
    kernel_size: Sequence[int],
    stride: Sequence[int],
    padding: Sequence[int],
    dilation: Sequence[int],
    subm: bool,
) -> tuple[list[Tensor], list[Tensor], Tensor]:
    """Per kernel offset the (input row, output row) pairs and the output sites.

    coords: int32[N, 1 + D] unique sites (N >= 1) within spatial_shape; out_shape: the output
    extent (conv_output_shape for a regular conv, spatial_shape for a submanifold one).
    Offsets k are numbered row-major over the kernel axes. A regular conv maps input site i
    to output o where o * stride = i + padding - k * dilation; its outputs are every such o
    inside out_shape, sorted by (batch, axes). A submanifold conv's outputs are the input
    sites, in their order, its kernel centred (padding is ignored): input = output + (k -
    kernel // 2) * dilation. Returns (in_idx, out_idx: one int64 tensor per offset, output
    rows unique within each, out_coords int32[M, 1 + D]).
    """
    device = coords.device
    c = coords.to(torch.int64)
    b, sites = c[:, 0], c[:, 1:]
    offsets = torch.tensor(
        list(itertools.product(*(range(k) for k in kernel_size))), dtype=torch.int64
    ).to(device)  # [kv, D]
    dil = torch.tensor(list(dilation), dtype=torch.int64).to(device)
    kv = math.prod(kernel_size)
    if subm:
        centre = torch.tensor([k // 2 for k in kernel_size], dtype=torch.int64).to(device)
        # Output o (an input site) reads input o + (k - centre) * dilation.
        query = sites[None] + (offsets - centre)[:, None] * dil  # [kv, N, D]
        shape = torch.tensor(list(spatial_shape), dtype=torch.int64).to(device)
        inside = ((query >= 0) & (query < shape)).all(dim=2)  # [kv, N]
        batch = b[None, :, None].expand(kv, -1, 1)
        row = lookup_sites(
            coords, torch.cat([batch, query], dim=2).view(-1, c.shape[1]), spatial_shape
        )
        row = row.view(kv, -1)
        k_idx, o_idx = torch.nonzero(inside & (row >= 0), as_tuple=True)  # sorted by k
        i_idx = row[k_idx, o_idx]
        out_coords = coords
    else:
        strd = torch.tensor(list(stride), dtype=torch.int64).to(device)
        pad = torch.tensor(list(padding), dtype=torch.int64).to(device)
        oshape = torch.tensor(list(out_shape), dtype=torch.int64).to(device)
        scaled = sites[None] + pad - offsets[:, None] * dil  # [kv, N, D] = o * stride
        o = torch.div(scaled, strd, rounding_mode="floor")
        valid = ((scaled - o * strd == 0) & (o >= 0) & (o < oshape)).all(dim=2)  # [kv, N]
        k_idx, i_idx = torch.nonzero(valid, as_tuple=True)  # sorted by k
        okey = site_keys(torch.cat([b[i_idx, None], o[k_idx, i_idx]], dim=1), out_shape)
        uniq, o_idx = torch.unique(okey, sorted=True, return_inverse=True)
        out_coords = sites_of_keys(uniq, out_shape)
    bounds = [0, *itertools.accumulate(torch.bincount(k_idx, minlength=kv).tolist())]
    in_idx = [i_idx[bounds[k] : bounds[k + 1]] for k in range(kv)]
    out_idx = [o_idx[bounds[k] : bounds[k + 1]] for k in range(kv)]
    return in_idx, out_idx, out_coords
