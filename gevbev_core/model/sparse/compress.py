"""Height compression of 3D sparse voxels into 2D sparse BEV tensors, and BEV cell geometry."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from gevbev_core.data.types import GridSpec
from gevbev_core.model.config import VoxelGridConfig
from gevbev_core.model.sparse.conv import SparseConv3d, SparseTensor
from gevbev_core.model.sparse.unet import ConvBnAct

__all__ = [
    "HeightCompression",
    "Sparse2D",
    "bev_grid",
    "cells_to_metric",
    "metric_to_cells",
]


def bev_grid(grid: VoxelGridConfig, stride: int, shape_yx: tuple[int, int]) -> GridSpec:
    """GridSpec of the stride-`stride` BEV cells: cell (row r = y index, col c = x index).

    Cell size voxel_size * stride; origin at (x_range[0], y_range[0]). shape_yx is the sparse
    tensor's (y, x) extent, which may exceed the metric range by a partial cell at odd sizes.
    """
    return GridSpec(
        resolution=grid.voxel_size * stride,
        width=shape_yx[1],
        height=shape_yx[0],
        origin_x=grid.x_range[0],
        origin_y=grid.y_range[0],
    )


def cells_to_metric(coords: Tensor, grid: GridSpec) -> Tensor:
    """Float32[M, 2] (x, y) cell centres, metres in the sensor frame, of int[M, 3] (b, y, x).

    A stride-s site with index i covers the stride-1 voxels s*i .. s*i + s - 1 along that axis
    (exact for kernel-2 and for kernel = stride convs; a kernel-3 stride-2 conv centres its
    receptive field half a stride-1 voxel lower, which MinkowskiEngine's reference reports as
    the centre instead: this module uses the cell convention throughout).
    """
    xy = coords[:, [2, 1]].to(torch.float64) + 0.5
    xy = xy * grid.resolution
    xy[:, 0] += grid.origin_x
    xy[:, 1] += grid.origin_y
    return xy.to(torch.float32)


def metric_to_cells(xy: Tensor, batch_index: Tensor, grid: GridSpec) -> tuple[Tensor, Tensor]:
    """Cells of metric points: (int32[M, 3] (b, y, x), bool[M] inside the grid).

    xy: float[M, 2] (x, y) metres in the sensor frame; batch_index: int[M]. Points outside keep
    their unclipped floor index (non-finite ones -1) and inside = False; computed in float64.
    """
    col = torch.floor((xy[:, 0].to(torch.float64) - grid.origin_x) / grid.resolution)
    row = torch.floor((xy[:, 1].to(torch.float64) - grid.origin_y) / grid.resolution)
    inside = (col >= 0) & (col < grid.width) & (row >= 0) & (row < grid.height)
    coords = torch.stack([batch_index.to(torch.float64), row, col], dim=1)
    coords = torch.nan_to_num(coords, nan=-1.0).clamp(-(2**31), 2**31 - 1)
    return coords.to(torch.int32), inside


@dataclass(frozen=True, eq=False)
class Sparse2D:
    """A sparse BEV feature map: active cells of a 2D grid, per batch sample.

    tensor: SparseTensor with features float32[M, C] and coords int32[M, 3] = (b, y, x),
    rows sorted by (b, y, x); grid: the metric geometry of the cells (GridSpec: row = y index,
    col = x index, centre x = origin_x + (col + 0.5) * resolution, likewise y; REP-103 sensor
    frame); stride: cell size in stride-1 voxels. Heads run 2D sparse convs on `tensor`.
    """

    tensor: SparseTensor
    grid: GridSpec
    stride: int

    def __post_init__(self) -> None:
        if self.tensor.ndim != 2:
            raise ValueError(f"Sparse2D needs a 2D SparseTensor, got {self.tensor.ndim}D")
        if self.tensor.spatial_shape != (self.grid.height, self.grid.width):
            raise ValueError(
                f"Sparse2D: tensor shape {self.tensor.spatial_shape} != grid "
                f"{(self.grid.height, self.grid.width)}"
            )

    @property
    def features(self) -> Tensor:
        return self.tensor.features

    @property
    def coords(self) -> Tensor:
        return self.tensor.coords

    @property
    def batch_size(self) -> int:
        return self.tensor.batch_size

    @property
    def num_cells(self) -> int:
        return self.tensor.num_sites

    def cell_centers(self) -> Tensor:
        """Float32[M, 2] metric (x, y) centres of the active cells."""
        return cells_to_metric(self.tensor.coords, self.grid)

    def replace_features(self, features: Tensor) -> Sparse2D:
        """Same cells, new float[M, C'] features."""
        return Sparse2D(self.tensor.replace_features(features), self.grid, self.stride)

    def dense(self) -> Tensor:
        """Float[B, C, H, W] with zeros at inactive cells (row = y index, col = x index)."""
        return self.tensor.dense()


def _sorted_2d(x: SparseTensor) -> SparseTensor:
    """Drop the single z cell of a compressed tensor and sort its rows by (b, y, x)."""
    if x.spatial_shape[0] != 1:
        raise ValueError(f"height compression left {x.spatial_shape[0]} z cells, expected 1")
    c = x.coords.to(torch.int64)
    ny, nx = x.spatial_shape[1], x.spatial_shape[2]
    order = torch.argsort((c[:, 0] * ny + c[:, 2]) * nx + c[:, 3])
    coords = x.coords[order][:, [0, 2, 3]].contiguous()
    return SparseTensor(x.features[order], coords, (ny, nx), x.batch_size)


class HeightCompression(nn.Module):
    """SparseConv3d with kernel = stride = (step, 1, 1) per step (+ BN + LeakyReLU), until a
    single z cell is left; then (b, z, y, x) -> (b, y, x).

    The reference compresses P2 with steps [3, 5] and P4 with [8] (15 and 8 z cells), 64
    channels. Every (y, x) column with an active voxel becomes one active BEV cell.
    """

    def __init__(
        self,
        in_channels: int,
        steps: Sequence[int],
        channels: Sequence[int],
        *,
        slope: float = 0.01,
        momentum: float = 0.1,
    ) -> None:
        super().__init__()
        if len(steps) != len(channels) or not steps:
            raise ValueError("HeightCompression: steps and channels need the same length >= 1")
        layers: list[nn.Module] = []
        cin = in_channels
        for step, cout in zip(steps, channels, strict=True):
            conv = SparseConv3d(cin, cout, (step, 1, 1), stride=(step, 1, 1))
            layers.append(ConvBnAct(conv, cout, slope=slope, momentum=momentum))
            cin = cout
        self.layers = nn.Sequential(*layers)
        self.out_channels = cin

    def forward(self, x: SparseTensor) -> SparseTensor:
        """3D SparseTensor [.., (z, y, x)] -> 2D SparseTensor (b, y, x), rows sorted."""
        return _sorted_2d(self.layers(x))
