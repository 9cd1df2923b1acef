"""The GevBEV backbone: points -> voxels -> sparse U-Net -> P0 per point, P2 / P4 BEV maps."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from gevbev_core.model.config import BackboneConfig
from gevbev_core.model.sparse.compress import HeightCompression, Sparse2D, bev_grid
from gevbev_core.model.sparse.conv import SparseTensor
from gevbev_core.model.sparse.sites import lookup_sites
from gevbev_core.model.sparse.unet import SparseUNet, UNetFeatures
from gevbev_core.model.sparse.voxelize import (
    POINT_FEATURE_DIM,
    PointBatch,
    VoxelEncoder,
    Voxels,
    point_features,
    voxelize,
)

__all__ = ["Backbone", "BackboneOutput"]


@dataclass(frozen=True, eq=False)
class BackboneOutput:
    """What the backbone hands to the heads. M = points inside the voxel grid.

    - p0_points: float32[M, config.p0_channels (64)] per-point features P0 = [stride-1 voxel
      feature of the point's voxel (32), the point's embedding from paper Eq. 1 (32)]; in the
      fast configuration the first part is a Linear-BN-ReLU of P2 at the point's stride-2 voxel.
      Computed for every point in training mode (its BN learns running statistics from all of
      them); None after an eval-mode forward, where Backbone.p0 computes the rows asked for
      (stage two's keypoints: a few thousand of ~100k points).
    - point_embed: float32[M, point_mlp[-1]] the embeddings (P0's second part);
      p1_voxels: the stride-1 decoder tensor when computed (P0's first part), else None.
    - point_index: int64[M] row in the input PointBatch of each P0 row (increasing): points
      outside the grid (x, y, z range) have no features.
    - point_batch: int64[M] batch index; point_xyz: float32[M, 3] their coordinates.
    - p2: Sparse2D at stride config.bev_strides[0] (2 by default: 0.4 m cells;
      config.p2_channels = 64) after height compression: input of the distribution heads
      (coordinate expansion, evidence, Gaussians).
    - p4: Sparse2D at stride config.bev_strides[1] (4 by default: 0.8 m cells,
      config.p4_channels = 64): input of the detection head (anchors at the cell centres).
    - p2_voxels / p4_voxels: the uncompressed 3D decoder tensors at strides 2 / 4, coords
      (b, z, y, x), for keypoint or voxel-level consumers.
    - voxels: the stride-1 voxel assignment (coords, point -> voxel map).
    All Sparse2D rows are sorted by (b, y, x); cell centres via Sparse2D.cell_centers().
    """

    p0_points: Tensor | None
    point_embed: Tensor
    p1_voxels: SparseTensor | None
    point_index: Tensor
    point_batch: Tensor
    point_xyz: Tensor
    p2: Sparse2D
    p4: Sparse2D
    p2_voxels: SparseTensor
    p4_voxels: SparseTensor
    voxels: Voxels


class Backbone(nn.Module):
    """Voxelization (paper Eq. 1-2), sparse U-Net, height compression; CPU or CUDA.

    forward(points: PointBatch) -> BackboneOutput. Samples of a batch never mix: the batch
    index is part of every sparse coordinate. Zero points give empty outputs of the right
    widths. The stages are exposed (`voxelize`, `unet.encode`, `unet.decode`, `compress`)
    for timing.
    """

    def __init__(self, config: BackboneConfig | None = None) -> None:
        super().__init__()
        self.config = config = config if config is not None else BackboneConfig()
        mom = config.bn_momentum
        self.voxel_encoder = VoxelEncoder(POINT_FEATURE_DIM, config.point_mlp, bn_momentum=mom)
        emb = self.voxel_encoder.out_channels
        self.unet = SparseUNet(config, emb)
        d4, d2, _ = config.decoder
        width = {1: config.p1_channels, 2: d2, 4: d4}  # of the decoder level at each stride
        self.p2_compression = HeightCompression(
            width[config.bev_strides[0]],
            config.p2_compress_steps,
            config.p2_compress_channels,
            slope=config.leaky_slope,
            momentum=mom,
        )
        self.p4_compression = HeightCompression(
            width[config.bev_strides[1]],
            config.p4_compress_steps,
            config.p4_compress_channels,
            slope=config.leaky_slope,
            momentum=mom,
        )
        self.p0_from_p2: nn.Module | None = None
        if not config.decoder_stride1:
            self.p0_from_p2 = nn.Sequential(
                nn.Linear(d2, config.p1_channels, bias=False),
                nn.BatchNorm1d(config.p1_channels, momentum=mom),
                nn.ReLU(inplace=True),
            )

    def voxelize(self, points: PointBatch) -> tuple[Voxels, SparseTensor, Tensor]:
        """Voxel assignment, stride-1 voxel features and point embeddings float32[M, C]."""
        voxels = voxelize(points, self.config.grid)
        idx = voxels.point_index
        feats = point_features(
            points.xyz.index_select(0, idx), points.intensity.index_select(0, idx)
        )
        x0, embed = self.voxel_encoder(feats, voxels)
        return voxels, x0, embed

    def point_voxel_features(
        self, p1: SparseTensor | None, p2: SparseTensor, voxels: Voxels, point_voxel: Tensor
    ) -> Tensor:
        """Voxel part of P0: float32[K, p1_channels] for the points whose stride-1 voxel rows
        are point_voxel int64[K] (voxels.point_voxel for all points in the grid)."""
        if p1 is not None:
            # p1 lives on the stride-1 voxel sites, in voxel order.
            return p1.features.index_select(0, point_voxel)
        assert self.p0_from_p2 is not None
        c = voxels.coords.index_select(0, point_voxel)
        q = torch.cat([c[:, :1], torch.div(c[:, 1:], 2, rounding_mode="floor")], dim=1)
        rows = lookup_sites(p2.coords, q, p2.spatial_shape)
        # A stride-2 conv (kernel 2 or 3) always activates the site floor(voxel / 2).
        if bool((rows < 0).any()):
            raise RuntimeError("a point's stride-2 voxel is not active: sparse conv bug")
        out: Tensor = self.p0_from_p2(p2.features.index_select(0, rows))
        return out

    def p0(self, feats: BackboneOutput, rows: Tensor) -> Tensor:
        """P0 float32[K, p0_channels] of the points at rows int64[K] of feats (its M points):
        gathered from feats.p0_points, or computed for those rows only after an eval-mode
        forward (the same values: eval-mode BN treats every row alone)."""
        if feats.p0_points is not None:
            return feats.p0_points.index_select(0, rows)
        if self.training:
            raise RuntimeError(
                "Backbone.p0: feats come from an eval-mode forward; compute P0 in eval mode"
            )
        return self._p0(
            feats.p1_voxels,
            feats.p2_voxels,
            feats.voxels,
            feats.voxels.point_voxel.index_select(0, rows),
            feats.point_embed.index_select(0, rows),
        )

    def _p0(
        self,
        p1: SparseTensor | None,
        p2: SparseTensor,
        voxels: Voxels,
        point_voxel: Tensor,
        embed: Tensor,
    ) -> Tensor:
        """P0 = [voxel part, embedding] of the points with stride-1 voxel rows point_voxel
        int64[K] and embeddings embed float32[K, C]."""
        return torch.cat([self.point_voxel_features(p1, p2, voxels, point_voxel), embed], dim=1)

    def compress(self, unet: UNetFeatures) -> tuple[Sparse2D, Sparse2D]:
        """Height compression of the decoder outputs at config.bev_strides (map, detection)
        into the BEV maps P2 and P4 (named after the default strides 2 and 4)."""
        grid = self.config.grid
        levels = {1: unet.p1, 2: unet.p2, 4: unet.p4}
        s_map, s_det = self.config.bev_strides
        map_level, det_level = levels[s_map], levels[s_det]
        assert map_level is not None and det_level is not None  # BackboneConfig checks it
        p2 = self.p2_compression(map_level)
        p4 = self.p4_compression(det_level)
        return (
            Sparse2D(p2, bev_grid(grid, s_map, p2.spatial_shape), s_map),
            Sparse2D(p4, bev_grid(grid, s_det, p4.spatial_shape), s_det),
        )

    def forward(self, points: PointBatch) -> BackboneOutput:
        voxels, x0, embed = self.voxelize(points)
        unet = self.unet.decode(self.unet.encode(x0))
        p0 = None
        if self.training:
            p0 = self._p0(unet.p1, unet.p2, voxels, voxels.point_voxel, embed)
        p2, p4 = self.compress(unet)
        idx = voxels.point_index
        return BackboneOutput(
            p0_points=p0,
            point_embed=embed,
            p1_voxels=unet.p1,
            point_index=idx,
            point_batch=points.batch_index.index_select(0, idx),
            point_xyz=points.xyz.index_select(0, idx),
            p2=p2,
            p4=p4,
            p2_voxels=unet.p2,
            p4_voxels=unet.p4,
            voxels=voxels,
        )
