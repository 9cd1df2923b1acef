"""The named networks of `gevbev train --network`: model configurations of one variant."""

from __future__ import annotations

import dataclasses

from gevbev_core.errors import ConfigError
from gevbev_core.model.config import BackboneConfig
from gevbev_core.model.gevbev import ModelConfig

__all__ = ["NETWORKS", "network_config"]

#: fast: the CPU backbone (kernel-2 downsampling, half U-Net widths; the shipped weights');
#: paper: the paper's U-Net widths; lite: fast on 0.4 m voxels, its stride-1 and stride-2
#: outputs compressed into the BEV maps (the same 0.4 m map and 0.8 m detection cells as
#: fast, without the 3D level at 0.2 m), one coordinate expansion shared by the road and
#: object heads.
NETWORKS = ("fast", "paper", "lite")


def network_config(name: str, variant: str = "gevbev") -> ModelConfig:
    """The ModelConfig of network `name` and `variant`."""
    if name not in NETWORKS:
        raise ConfigError(f"network must be one of {NETWORKS}, got {name!r}")
    config = ModelConfig.for_variant(variant)
    if name == "paper":
        return dataclasses.replace(config, backbone=BackboneConfig.paper())
    if name == "lite":
        fast = config.backbone
        lite = dataclasses.replace(
            fast,
            grid=dataclasses.replace(fast.grid, voxel_size=0.4),
            decoder_stride1=True,
            bev_strides=(1, 2),
        )
        return dataclasses.replace(config, backbone=lite, shared_expansion=True)
    return config
