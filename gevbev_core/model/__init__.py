"""Backbone: voxelization, CPU-correct sparse convolution, sparse U-Net, height compression."""

from gevbev_core.model.backbone import Backbone, BackboneOutput
from gevbev_core.model.compress import (
    HeightCompression,
    Sparse2D,
    bev_grid,
    cells_to_metric,
    metric_to_cells,
)
from gevbev_core.model.config import BackboneConfig, VoxelGridConfig
from gevbev_core.model.spconv_cpu import (
    SparseConv2d,
    SparseConv3d,
    SparseInverseConv2d,
    SparseInverseConv3d,
    SparseTensor,
    SubMConv2d,
    SubMConv3d,
    ensure_spconv_cpu_patched,
)
from gevbev_core.model.unet import SparseUNet, UNetFeatures, lookup_sites
from gevbev_core.model.voxelize import PointBatch, VoxelEncoder, Voxels, point_features, voxelize

__all__ = [
    "Backbone",
    "BackboneConfig",
    "BackboneOutput",
    "HeightCompression",
    "PointBatch",
    "Sparse2D",
    "SparseConv2d",
    "SparseConv3d",
    "SparseInverseConv2d",
    "SparseInverseConv3d",
    "SparseTensor",
    "SparseUNet",
    "SubMConv2d",
    "SubMConv3d",
    "UNetFeatures",
    "VoxelEncoder",
    "VoxelGridConfig",
    "Voxels",
    "bev_grid",
    "cells_to_metric",
    "ensure_spconv_cpu_patched",
    "lookup_sites",
    "metric_to_cells",
    "point_features",
    "voxelize",
]
