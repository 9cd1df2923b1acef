"""Sparse 3D U-Net of GevBEV: encoder to stride 8, inverse-conv decoder with shortcuts."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from gevbev_core.model.config import BackboneConfig
from gevbev_core.model.sparse.conv import (
    SparseConv3d,
    SparseInverseConv3d,
    SparseTensor,
    SubMConv3d,
)

__all__ = ["ConvBnAct", "SparseUNet", "UNetFeatures", "cat_features"]


class ConvBnAct(nn.Module):
    """A sparse conv, BatchNorm1d over the active sites, then LeakyReLU (or ReLU)."""

    def __init__(self, conv: nn.Module, channels: int, *, slope: float | None, momentum: float):
        super().__init__()
        self.conv = conv
        self.bn = nn.BatchNorm1d(channels, momentum=momentum)
        self.act: nn.Module = nn.ReLU() if slope is None else nn.LeakyReLU(slope)

    def forward(self, x: SparseTensor) -> SparseTensor:
        y: SparseTensor = self.conv(x)
        if y.num_sites == 0:
            return y
        return y.replace_features(self.act(self.bn(y.features)))


def cat_features(a: SparseTensor, b: SparseTensor) -> SparseTensor:
    """Channel concatenation [a, b] of two tensors on the very same sites (same coords object)."""
    if a.coords is not b.coords:
        raise ValueError("cat_features: the tensors are not on the same sites")
    return a.replace_features(torch.cat([a.features, b.features], dim=1))


@dataclass(frozen=True, eq=False)
class UNetFeatures:
    """Sparse U-Net outputs; strides relative to the stride-1 voxels.

    x1: encoder stride 1 (conv1); p4 / p2: decoder at strides 4 / 2 (inputs of the height
    compression); p1: final stride-1 layer, or None when the stride-1 decoder is skipped.
    """

    x1: SparseTensor
    p2: SparseTensor
    p4: SparseTensor
    p1: SparseTensor | None


class SparseUNet(nn.Module):
    """Encoder conv1 (stride 1) and conv2-4 (strides 2, 4, 8); decoder of inverse convs.

    Each encoder block: strided SparseConv3d (kernel config.down_kernel) + 2 SubMConv3d.
    Each decoder block: SparseInverseConv3d back onto the encoder sites of the finer level +
    2 SubMConv3d, its input being [encoder shortcut, decoder output] of the coarser level
    (none at stride 8). Every conv: BN + LeakyReLU; the final stride-1 layer on
    [x1, decoder stride 1]: BN + ReLU (as the reference's out_layer).
    """

    def __init__(self, config: BackboneConfig, in_channels: int) -> None:
        super().__init__()
        self.config = config
        k, p = config.down_kernel, config.down_padding
        slope, mom = config.leaky_slope, config.bn_momentum

        def subm(cin: int, cout: int, level: int) -> ConvBnAct:
            conv = SubMConv3d(cin, cout, 3, indice_key=f"subm{level}")
            return ConvBnAct(conv, cout, slope=slope, momentum=mom)

        self.conv1 = subm(in_channels, config.conv1, 1)
        blocks: list[nn.Module] = []
        cin = config.conv1
        for level, cout in zip((2, 4, 8), config.encoder, strict=True):
            down = SparseConv3d(cin, cout, k, stride=2, padding=p, indice_key=f"down{level}")
            blocks.append(
                nn.Sequential(
                    ConvBnAct(down, cout, slope=slope, momentum=mom),
                    subm(cout, cout, level),
                    subm(cout, cout, level),
                )
            )
            cin = cout
        self.encoder = nn.ModuleList(blocks)

        e1, e2, e4, e8 = config.conv1, *config.encoder
        d4, d2, d1 = config.decoder
        up_specs: list[tuple[int, int, int, int]] = [(e8, d4, d4, 8), (e4 + d4, d2, d2, 4)]
        if config.decoder_stride1:
            up_specs.append((e2 + d2, d1, config.p1_channels, 2))
        ups: list[nn.Module] = []
        for cin_up, mid, cout, level in up_specs:
            inv = SparseInverseConv3d(cin_up, mid, k, indice_key=f"down{level}")
            finer = level // 2
            ups.append(
                nn.Sequential(
                    ConvBnAct(inv, mid, slope=slope, momentum=mom),
                    subm(mid, mid, finer),
                    subm(mid, cout, finer),
                )
            )
        self.decoder = nn.ModuleList(ups)
        self.out_layer: ConvBnAct | None = None
        if config.decoder_stride1:
            out_conv = SubMConv3d(
                e1 + config.p1_channels, config.p1_channels, 3, indice_key="subm1"
            )
            self.out_layer = ConvBnAct(out_conv, config.p1_channels, slope=None, momentum=mom)

    def encode(self, voxels: SparseTensor) -> list[SparseTensor]:
        """[x1, x2, x4, x8]: encoder outputs at strides 1, 2, 4, 8."""
        outs = [self.conv1(voxels)]
        for block in self.encoder:
            outs.append(block(outs[-1]))
        return outs

    def decode(self, enc: list[SparseTensor]) -> UNetFeatures:
        """Decoder over the encoder outputs of `encode`."""
        x1, x2, x4, x8 = enc
        p4: SparseTensor = self.decoder[0](x8)
        p2: SparseTensor = self.decoder[1](cat_features(x4, p4))
        p1: SparseTensor | None = None
        if self.out_layer is not None:
            d1: SparseTensor = self.decoder[2](cat_features(x2, p2))
            p1 = self.out_layer(cat_features(x1, d1))
        return UNetFeatures(x1=x1, p2=p2, p4=p4, p1=p1)

    def forward(self, voxels: SparseTensor) -> UNetFeatures:
        return self.decode(self.encode(voxels))
