"""Point features and voxelization with per-voxel centring (paper Eq. 1-2)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn

from gevbev_core.model.config import VoxelGridConfig
from gevbev_core.model.sparse.conv import SparseTensor

__all__ = [
    "POINT_FEATURE_DIM",
    "PointBatch",
    "VoxelEncoder",
    "Voxels",
    "point_features",
    "voxel_mean",
    "voxelize",
]

#: Width of f = [x, y, z, d, cos(theta), sin(theta), i].
POINT_FEATURE_DIM = 7


def point_features(
    xyz: Tensor | NDArray[np.floating], intensity: Tensor | NDArray[np.floating]
) -> Tensor:
    """f = [x, y, z, d, cos(theta), sin(theta), i] per point: float32[N, 7].

    xyz: float[N, 3] in the sensor frame (REP-103), metres; intensity: float[N] in [0, 1], -1
    for free-space points. d = hypot(x, y) is the planar range and theta = atan2(y, x) the
    azimuth (a point on the z axis gets theta = 0). Numpy inputs become CPU tensors.
    """
    xyz_t = torch.as_tensor(xyz).to(torch.float32)
    inten = torch.as_tensor(intensity).to(device=xyz_t.device, dtype=torch.float32)
    if xyz_t.ndim != 2 or xyz_t.shape[1] != 3:
        raise ValueError(f"point_features: xyz must be [N, 3], got {tuple(xyz_t.shape)}")
    if inten.shape != (xyz_t.shape[0],):
        raise ValueError(
            f"point_features: intensity must be [{xyz_t.shape[0]}], got {tuple(inten.shape)}"
        )
    x, y = xyz_t[:, 0], xyz_t[:, 1]
    theta = torch.atan2(y, x)
    return torch.stack(
        [x, y, xyz_t[:, 2], torch.hypot(x, y), torch.cos(theta), torch.sin(theta), inten], dim=1
    )


@dataclass(frozen=True, eq=False)
class PointBatch:
    """Points of B samples (CAVs or frames) stacked: the backbone's input.

    xyz: float32[N, 3] (each sample in its own sensor frame, REP-103, metres); intensity:
    float32[N] ([0, 1], -1 for free-space points); batch_index: int64[N] in [0, batch_size).
    """

    xyz: Tensor
    intensity: Tensor
    batch_index: Tensor
    batch_size: int

    def __post_init__(self) -> None:
        n = self.xyz.shape[0]
        if self.xyz.ndim != 2 or self.xyz.shape[1] != 3:
            raise ValueError(f"PointBatch.xyz must be [N, 3], got {tuple(self.xyz.shape)}")
        if self.intensity.shape != (n,) or self.batch_index.shape != (n,):
            raise ValueError(
                f"PointBatch.intensity and .batch_index must be [{n}], got "
                f"{tuple(self.intensity.shape)} and {tuple(self.batch_index.shape)}"
            )
        if self.batch_index.dtype != torch.int64:
            raise ValueError(f"PointBatch.batch_index must be int64, got {self.batch_index.dtype}")
        if self.batch_size < 1:
            raise ValueError(f"PointBatch.batch_size must be >= 1, got {self.batch_size}")
        if n and (
            int(self.batch_index.min()) < 0 or int(self.batch_index.max()) >= self.batch_size
        ):
            raise ValueError(f"PointBatch.batch_index must lie in [0, {self.batch_size})")

    @staticmethod
    def from_clouds(
        clouds: Sequence[tuple[NDArray[np.floating], NDArray[np.floating]]],
        device: torch.device | str = "cpu",
    ) -> PointBatch:
        """Stack (xyz float[N_b, 3], intensity float[N_b]) pairs; sample b gets batch index b."""
        if not clouds:
            raise ValueError("PointBatch.from_clouds needs at least one cloud")
        xyz = np.concatenate([np.asarray(c[0], dtype=np.float32).reshape(-1, 3) for c in clouds])
        inten = np.concatenate([np.asarray(c[1], dtype=np.float32).reshape(-1) for c in clouds])
        counts = [len(np.asarray(c[0]).reshape(-1, 3)) for c in clouds]
        batch = np.repeat(np.arange(len(clouds), dtype=np.int64), counts)
        return PointBatch(
            torch.from_numpy(xyz).to(device),
            torch.from_numpy(inten).to(device),
            torch.from_numpy(batch).to(device),
            len(clouds),
        )

    def to(self, device: torch.device | str) -> PointBatch:
        return PointBatch(
            self.xyz.to(device),
            self.intensity.to(device),
            self.batch_index.to(device),
            self.batch_size,
        )


@dataclass(frozen=True, eq=False)
class Voxels:
    """Occupied stride-1 voxels of a PointBatch and the point -> voxel map.

    coords: int32[V, 4] = (batch, z, y, x), unique, sorted by (b, z, y, x);
    point_index: int64[M] rows of the PointBatch inside the grid (M <= N, increasing);
    point_voxel: int64[M] voxel row of each of those points; num_points: int64[V] (>= 1).
    """

    coords: Tensor
    point_index: Tensor
    point_voxel: Tensor
    num_points: Tensor
    spatial_shape: tuple[int, int, int]
    batch_size: int

    @property
    def num_voxels(self) -> int:
        return int(self.coords.shape[0])


def voxelize(points: PointBatch, grid: VoxelGridConfig) -> Voxels:
    """Assign every point inside the grid to its voxel (geometry only, nothing learned).

    Cell indices are floor((p - min) / voxel_size) computed in float64, so a point exactly on
    a voxel border goes to the upper voxel and points at max (or non-finite) are dropped.
    """
    nz, ny, nx = grid.grid_shape
    xyz = points.xyz.to(torch.float64)
    mins = torch.tensor(
        [grid.x_range[0], grid.y_range[0], grid.z_range[0]],
        dtype=torch.float64,
        device=xyz.device,
    )
    cell = torch.floor((xyz - mins) / grid.voxel_size)
    upper = torch.tensor([nx, ny, nz], dtype=torch.float64, device=xyz.device)
    inside = ((cell >= 0) & (cell < upper)).all(dim=1)
    point_index = torch.nonzero(inside).reshape(-1)
    ci = cell.index_select(0, point_index).to(torch.int64)
    b = points.batch_index.index_select(0, point_index)
    key = ((b * nz + ci[:, 2]) * ny + ci[:, 1]) * nx + ci[:, 0]
    uniq, point_voxel = torch.unique(key, sorted=True, return_inverse=True)
    num_points = torch.bincount(point_voxel, minlength=uniq.shape[0])
    coords = torch.stack(
        [uniq // (nz * ny * nx), (uniq // (ny * nx)) % nz, (uniq // nx) % ny, uniq % nx], dim=1
    ).to(torch.int32)
    return Voxels(
        coords,
        point_index,
        point_voxel.reshape(-1),
        num_points,
        (nz, ny, nx),
        points.batch_size,
    )


def voxel_mean(values: Tensor, point_voxel: Tensor, num_points: Tensor) -> Tensor:
    """Float[V, C] mean of float[M, C] point values per voxel (num_points: int64[V], all >= 1)."""
    total = values.new_zeros((num_points.shape[0], values.shape[1]))
    total.index_add_(0, point_voxel, values)
    return total / num_points.to(values.dtype).unsqueeze(1)


class VoxelEncoder(nn.Module):
    """Paper Eq. 1-2: mlp([f, f - mean_v f]) per point, then the mean per voxel.

    The MLP is (Linear without bias, BatchNorm1d, ReLU) per width in `channels`, from input
    2 * in_channels (14 for the 7 point features).
    """

    def __init__(
        self,
        in_channels: int = POINT_FEATURE_DIM,
        channels: Sequence[int] = (32, 32),
        bn_momentum: float = 0.1,
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = 2 * in_channels
        for c in channels:
            layers += [
                nn.Linear(width, c, bias=False),
                nn.BatchNorm1d(c, momentum=bn_momentum),
                nn.ReLU(inplace=True),
            ]
            width = c
        self.mlp = nn.Sequential(*layers)
        self.in_channels = in_channels
        self.out_channels = width

    def forward(self, features: Tensor, voxels: Voxels) -> tuple[SparseTensor, Tensor]:
        """features: float32[M, in_channels] of the points in voxels.point_index order.

        Returns the stride-1 SparseTensor (float32[V, C] voxel features on voxels.coords) and
        the point embeddings float32[M, C] (f~_vi of Eq. 1, re-used for P0).
        """
        if features.shape != (voxels.point_voxel.shape[0], self.in_channels):
            raise ValueError(
                f"VoxelEncoder: features must be [{voxels.point_voxel.shape[0]}, "
                f"{self.in_channels}], got {tuple(features.shape)}"
            )
        mean = voxel_mean(features, voxels.point_voxel, voxels.num_points)
        centred = torch.cat([features, features - mean.index_select(0, voxels.point_voxel)], 1)
        embed: Tensor = self.mlp(centred)
        voxel_feat = voxel_mean(embed, voxels.point_voxel, voxels.num_points)
        tensor = SparseTensor(voxel_feat, voxels.coords, voxels.spatial_shape, voxels.batch_size)
        return tensor, embed
