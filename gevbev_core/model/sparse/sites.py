"""Sparse sites as int64 keys: one linear key per (batch, axes...) site, lookups by key."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = ["lookup_sites", "site_keys", "sites_of_keys"]


def site_keys(sites: Tensor, spatial_shape: Sequence[int]) -> Tensor:
    """int64[...] key of int[..., 1 + D] sites (batch, axes slowest first) within
    spatial_shape, the last axis fastest: keys sort as the sites do by (batch, axes)."""
    key = sites[..., 0].to(torch.int64)
    for axis, n in enumerate(spatial_shape):
        key = key * n + sites[..., axis + 1].to(torch.int64)
    return key


def sites_of_keys(key: Tensor, spatial_shape: Sequence[int]) -> Tensor:
    """int32[M, 1 + D] sites of int64[M] keys made by site_keys."""
    cols = []
    for n in reversed(spatial_shape):
        cols.append(key % n)
        key = torch.div(key, n, rounding_mode="floor")
    return torch.stack([key, *reversed(cols)], dim=1).to(torch.int32)


def lookup_sites(table: Tensor, query: Tensor, spatial_shape: Sequence[int]) -> Tensor:
    """Row of each query site in table, -1 where absent: int64[Q].

    table: int32[T, 1 + D] unique sites; query: int[Q, 1 + D]; both (batch, axes slowest
    first) within spatial_shape (a query outside it may alias a site: mask those first).
    Sort + binary search on site_keys, no Python loop.
    """
    tkey = site_keys(table, spatial_shape)
    order = torch.argsort(tkey)
    sorted_key = tkey[order]
    qkey = site_keys(query, spatial_shape)
    if sorted_key.numel() == 0:
        return torch.full_like(qkey, -1)
    pos = torch.searchsorted(sorted_key, qkey).clamp_(max=sorted_key.numel() - 1)
    found = sorted_key[pos] == qkey
    return torch.where(found, order[pos], torch.full_like(pos, -1))
