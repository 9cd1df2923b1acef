"""Slow, obviously-correct dense references for the sparse convolutions and random fixtures."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from gevbev_core.model.sparse.conv import SparseTensor


def random_sites(
    n: int,
    shape: tuple[int, ...],
    batch_size: int,
    seed: int,
    *,
    channels: int = 4,
    dtype: torch.dtype = torch.float64,
) -> SparseTensor:
    """n unique random sites (b, *axes) of a batch, with N(0, 1) features float[n, channels]."""
    g = torch.Generator().manual_seed(seed)
    volume = batch_size
    for s in shape:
        volume *= s
    flat = torch.randperm(volume, generator=g)[:n]
    cols = []
    for s in reversed(shape):
        cols.append(flat % s)
        flat = flat // s
    coords = torch.stack([flat, *reversed(cols)], dim=1).to(torch.int32)
    feats = torch.randn(n, channels, generator=g, dtype=dtype)
    return SparseTensor(feats, coords, shape, batch_size)


def to_dense(features: Tensor, coords: Tensor, shape: tuple[int, ...], batch: int) -> Tensor:
    """Differentiable scatter of float[N, C] features to float[B, C, *shape]."""
    dense = features.new_zeros((batch, *shape, features.shape[1]))
    index = tuple(coords[:, i].long() for i in range(coords.shape[1]))
    dense = dense.index_put(index, features)
    return dense.movedim(-1, 1)


def gather(dense: Tensor, coords: Tensor) -> Tensor:
    """Float[N, C] values of float[B, C, *shape] at int[N, 1 + D] sites."""
    index = tuple(coords[:, i].long() for i in range(coords.shape[1]))
    return dense.movedim(1, -1)[index]


def _pad_end(dense: Tensor, need: list[int]) -> Tensor:
    """Zero-pad the spatial axes at their end up to `need` cells (no-op where larger)."""
    pads: list[int] = []
    for axis in reversed(range(len(need))):
        have = dense.shape[2 + axis]
        pads += [0, max(need[axis] - have, 0)]
    return F.pad(dense, pads)


def dense_conv(
    features: Tensor,
    coords: Tensor,
    shape: tuple[int, ...],
    batch: int,
    weight: Tensor,
    *,
    stride: tuple[int, ...],
    padding: tuple[int, ...],
    out_shape: tuple[int, ...],
) -> Tensor:
    """Dense torch conv of the scattered input; weight float[C_out, *k, C_in] (KRSC).

    Returns float[B, C_out, *out_shape]: the input is padded at the end so that torch's floor
    mode reaches out_shape.
    """
    ndim = len(shape)
    ksize = weight.shape[1:-1]
    need = [
        (o - 1) * s - 2 * p + k
        for o, s, p, k in zip(out_shape, stride, padding, ksize, strict=True)
    ]
    dense = _pad_end(to_dense(features, coords, shape, batch), need)
    conv = F.conv3d if ndim == 3 else F.conv2d
    out = conv(dense, weight.movedim(-1, 1), stride=stride, padding=padding)
    assert tuple(out.shape[2:]) == tuple(out_shape), (out.shape, out_shape)
    return out


def dense_conv_transpose(
    features: Tensor,
    coords: Tensor,
    shape: tuple[int, ...],
    batch: int,
    weight: Tensor,
    *,
    stride: tuple[int, ...],
    padding: tuple[int, ...],
    out_shape: tuple[int, ...],
) -> Tensor:
    """Dense transposed conv y[o * s - p + k] += W[:, k, :] @ x[o]: float[B, C_out, *out_shape]."""
    ndim = len(shape)
    dense = to_dense(features, coords, shape, batch)
    convt = F.conv_transpose3d if ndim == 3 else F.conv_transpose2d
    full = convt(dense, weight.movedim(-1, 0), stride=stride)
    full = _pad_end(full, [p + n for p, n in zip(padding, out_shape, strict=True)])
    index = [slice(None), slice(None)] + [
        slice(p, p + n) for p, n in zip(padding, out_shape, strict=True)
    ]
    return full[tuple(index)]


def receptive_sites(
    coords: Tensor,
    shape: tuple[int, ...],
    batch: int,
    *,
    ksize: tuple[int, ...],
    stride: tuple[int, ...],
    padding: tuple[int, ...],
    out_shape: tuple[int, ...],
) -> set[tuple[int, ...]]:
    """Output sites whose receptive field holds an active input, by brute force over offsets."""
    out: set[tuple[int, ...]] = set()
    offsets = torch.cartesian_prod(*[torch.arange(k) for k in ksize]).reshape(-1, len(ksize))
    for c in coords.tolist():
        b, pos = c[0], c[1:]
        for off in offsets.tolist():
            # input = o * s - p + k  =>  o = (input + p - k) / s
            o = []
            for x, p, k, s, n in zip(pos, padding, off, stride, out_shape, strict=True):
                num = x + p - k
                if num % s or not 0 <= num // s < n:
                    break
                o.append(num // s)
            else:
                out.add((b, *o))
    return out
