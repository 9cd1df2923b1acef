"""Coordinate expansion of the distribution head: expanding 2D convs on P2, sparse or dense."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from gevbev_core.model.sparse.compress import Sparse2D
from gevbev_core.model.sparse.conv import SparseConv2d, SparseTensor

__all__ = ["CoordinateExpansion", "batch_norm_any"]


def batch_norm_any(bn: nn.BatchNorm1d, x: Tensor) -> Tensor:
    """BN that also works on 0 or 1 rows in training: running statistics, no update, there
    (torch refuses one row and would write NaN statistics for zero rows)."""
    if not bn.training or x.shape[0] > 1:
        out: Tensor = bn(x)
        return out
    return F.batch_norm(x, bn.running_mean, bn.running_var, bn.weight, bn.bias, False, 0.0, bn.eps)


#: Gathered output-gradient floats per row chunk of _SparseInputConv2d's backward (16 MB).
_CHUNK_FLOATS = 1 << 22


def _grid_conv(
    x: Tensor,
    weight: Tensor,
    rows: Tensor,
    dims: tuple[int, int, int],
    dtype: torch.dtype | None = None,
) -> Tensor:
    """Dense conv2d (stride 1, padding k // 2) of x float[N, C_in] placed on `rows` of the
    flattened zero [B * H * W] grid (dims = (B, H, W)), in `dtype` (None: x's): float[B * H
    * W, C_out] in x's dtype, channels last. weight: float[C_out, k, k, C_in]."""
    b, h, w = dims
    # index_copy / index_select on flattened rows (and their backward passes) are faster on
    # CPU than tensor-index put / get (platform-notes).
    grid = x.new_zeros((b * h * w, x.shape[1]))
    grid.index_copy_(0, rows, x)  # in place: the out-of-place one copies the zeros again
    # Sparse weight [C_out, ky, kx, C_in] is torch's cross-correlation kernel
    # [C_out, C_in, ky, kx]: input cell = output cell - padding + offset.
    x_in = grid.view(b, h, w, -1).permute(0, 3, 1, 2)
    w_in = weight.permute(0, 3, 1, 2)
    if dtype is not None:
        x_in, w_in = x_in.to(dtype), w_in.to(dtype)
    y = F.conv2d(x_in, w_in, padding=weight.shape[1] // 2).to(x.dtype)
    return y.permute(0, 2, 3, 1).reshape(b * h * w, -1)


class _SparseInputConv2d(torch.autograd.Function):
    """Dense conv2d (stride 1, padding k // 2) of features that live on a few grid rows only:
    the first expansion layer, whose input is P2 (24 % of the cells of a 64-beam bench batch).

    forward(x, weight, rows, dims) = _grid_conv(x, weight, rows, dims), the dense conv
    (mkldnn); the backward only works on the N input rows: it
    gathers the output gradient at each row's k * k shifted cells (g: [N, k * k * C_out], in
    row chunks), then grad_x = g @ w and grad_w = g^T @ x, instead of the dense backward over
    all B * H * W cells (which computes a gradient for every empty cell too).
    """

    @staticmethod
    def forward(
        ctx: Any, x: Tensor, weight: Tensor, rows: Tensor, dims: tuple[int, int, int]
    ) -> Tensor:
        ctx.save_for_backward(x, weight, rows)
        ctx.dims = dims
        return _grid_conv(x, weight, rows, dims)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, Tensor | None, None, None]:
        x, weight, rows = ctx.saved_tensors
        b, h, w = ctx.dims
        c_out, k, c_in = weight.shape[0], weight.shape[1], weight.shape[3]
        p = k // 2
        # The output gradient on a grid padded by p: every shifted cell of an input row exists.
        hp, wp = h + 2 * p, w + 2 * p
        padded = grad.new_zeros((b, hp, wp, c_out))
        padded[:, p : p + h, p : p + w] = grad.reshape(b, h, w, c_out)
        padded = padded.view(-1, c_out)
        bi = torch.div(rows, h * w, rounding_mode="floor")
        yx = rows - bi * (h * w)
        yi = torch.div(yx, w, rounding_mode="floor")
        base = (bi * hp + yi) * wp + (yx - yi * w)
        # Input cell i feeds output cell i + p - (dy, dx), i.e. padded cell i + 2p - (dy, dx).
        shift = torch.tensor(
            [(2 * p - dy) * wp + (2 * p - dx) for dy in range(k) for dx in range(k)],
            dtype=base.dtype,
            device=base.device,
        )
        w_rows = weight.permute(1, 2, 0, 3).reshape(k * k * c_out, c_in)  # [(dy, dx, o), i]
        grad_x = x.new_empty(x.shape) if ctx.needs_input_grad[0] else None
        grad_w = weight.new_zeros((k * k * c_out, c_in)) if ctx.needs_input_grad[1] else None
        # Row chunks of <= _CHUNK_FLOATS gathered floats, [n, k * k * C_out]: two GEMMs each.
        step = max(1, _CHUNK_FLOATS // (k * k * c_out))
        for start in range(0, x.shape[0], step):
            stop = min(start + step, x.shape[0])
            cells = (base[start:stop, None] + shift).reshape(-1)
            g = padded.index_select(0, cells).view(stop - start, -1)
            if grad_x is not None:
                torch.mm(g, w_rows, out=grad_x[start:stop])
            if grad_w is not None:
                grad_w.addmm_(g.t(), x[start:stop])
        if grad_w is not None:
            grad_w = grad_w.view(k, k, c_out, c_in).permute(2, 0, 1, 3).contiguous()
        return grad_x, grad_w, None, None


def _sparse_input_conv2d(
    x: Tensor, weight: Tensor, rows: Tensor, dims: tuple[int, int, int]
) -> Tensor:
    out: Tensor = _SparseInputConv2d.apply(x, weight, rows, dims)  # type: ignore[no-untyped-call]
    return out


class CoordinateExpansion(nn.Module):
    """Coordinate-expanding 2D sparse convs on P2: each a regular (not submanifold) SparseConv2d
    with stride 1 and padding k // 2, which creates every site within k // 2 cells (Chebyshev)
    of an active one, clipped to the grid; then LeakyReLU and BN, in the reference's order
    (conv, activation, norm). Gaps between laser rings close within the total growth.

    forward(p2: Sparse2D) -> Sparse2D with `channels` features, rows sorted by (b, y, x), same
    grid and stride. executor "sparse" runs the convs on index pairs (sparse.conv); "dense"
    runs the same weights as masked dense conv2d on the [B, C, H, W] grid (zeros off the active
    set, the output sites from a max-pool of the occupancy): the same sites and, up to float
    summation order, the same features; much faster once the expansion fills most of the grid
    (a 64-beam sweep fills about 95 % of it), at B * C * H * W floats of memory. With
    gradients, the first layer's backward runs on the P2 rows only (_SparseInputConv2d).

    dense_dtype (attribute, default None = the features' dtype): the precision of the dense
    convs in eval mode; torch.bfloat16 halves their time on CPUs with native bf16
    (GevBEV.set_head_precision). Training runs them in the features' dtype, and so does the
    first layer of any pass with gradients.
    """

    def __init__(
        self,
        in_channels: int,
        channels: int,
        kernels: Sequence[int],
        *,
        slope: float = 0.01,
        momentum: float = 0.1,
        executor: Literal["sparse", "dense"] = "dense",
    ) -> None:
        super().__init__()
        self.kernels = tuple(kernels)
        self.executor = executor
        self.convs = nn.ModuleList()
        self.norms = nn.ModuleList()
        cin = in_channels
        for k in self.kernels:
            self.convs.append(SparseConv2d(cin, channels, k, padding=k // 2))
            self.norms.append(nn.BatchNorm1d(channels, momentum=momentum))
            cin = channels
        self.act = nn.LeakyReLU(slope)
        self.out_channels = cin
        self.dense_dtype: torch.dtype | None = None

    def _layers(self) -> list[tuple[SparseConv2d, nn.BatchNorm1d]]:
        out = []
        for conv, bn in zip(self.convs, self.norms, strict=True):
            assert isinstance(conv, SparseConv2d) and isinstance(bn, nn.BatchNorm1d)
            out.append((conv, bn))
        return out

    def forward(self, p2: Sparse2D) -> Sparse2D:
        if self.executor == "dense":
            return self._forward_dense(p2)
        # A fresh tensor: the expansion's pairs must not land in the backbone's index cache.
        x = SparseTensor(p2.features, p2.coords, p2.tensor.spatial_shape, p2.batch_size)
        for conv, bn in self._layers():
            y: SparseTensor = conv(x)
            x = y.replace_features(batch_norm_any(bn, self.act(y.features)))
        c = x.coords.to(torch.int64)
        ny, nx = x.spatial_shape
        order = torch.argsort((c[:, 0] * ny + c[:, 1]) * nx + c[:, 2])
        out = SparseTensor(
            x.features[order], x.coords[order].contiguous(), x.spatial_shape, x.batch_size
        )
        return Sparse2D(out, p2.grid, p2.stride)

    def _forward_dense(self, p2: Sparse2D) -> Sparse2D:
        b = p2.batch_size
        h, w = p2.tensor.spatial_shape
        feats = p2.features
        idx = p2.coords.to(torch.int64)
        occ = feats.new_zeros((b, 1, h, w))
        occ[idx[:, 0], 0, idx[:, 1], idx[:, 2]] = 1.0
        rows = (idx[:, 0] * h + idx[:, 1]) * w + idx[:, 2]  # of the flattened grid
        low = None if self.training else self.dense_dtype
        for layer, (conv, bn) in enumerate(self._layers()):
            k = conv.kernel_size[0]
            grads = torch.is_grad_enabled() and (feats.requires_grad or conv.weight.requires_grad)
            if layer == 0 and grads:
                y = _sparse_input_conv2d(feats, conv.weight, rows, (b, h, w))
            else:
                y = _grid_conv(feats, conv.weight, rows, (b, h, w), low)
            # A regular conv's output sites: every cell whose window holds an active input.
            occ = F.max_pool2d(occ, k, stride=1, padding=k // 2)
            idx = torch.nonzero(occ[:, 0] > 0)  # sorted by (b, y, x)
            rows = (idx[:, 0] * h + idx[:, 1]) * w + idx[:, 2]
            feats = batch_norm_any(bn, self.act(y.index_select(0, rows)))
        out = SparseTensor(feats, idx.to(torch.int32), (h, w), b)
        return Sparse2D(out, p2.grid, p2.stride)
