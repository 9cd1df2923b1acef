"""Backbone configuration: level shapes, presets, loading and validation."""

from __future__ import annotations

import pytest

from gevbev_core.errors import ConfigError
from gevbev_core.model.config import BackboneConfig, VoxelGridConfig


def test_paper_and_fast_level_shapes() -> None:
    paper, fast = BackboneConfig.paper(), BackboneConfig.fast()
    expected = [(30, 500, 500), (15, 250, 250), (8, 125, 125), (4, 63, 63)]
    assert paper.level_shapes() == expected
    assert fast.level_shapes() == expected  # kernel 2 grows odd extents instead of dropping
    assert (paper.down_kernel, paper.down_padding, paper.decoder_stride1) == (3, 1, True)
    assert (fast.down_kernel, fast.down_padding, fast.decoder_stride1) == (2, 0, False)
    for cfg in (paper, fast):
        assert (cfg.p0_channels, cfg.p2_channels, cfg.p4_channels) == (64, 64, 64)


def test_from_dict_roundtrip_and_errors() -> None:
    cfg = BackboneConfig.from_dict(
        {"down_kernel": 2, "encoder": [16, 32, 64], "grid": {"x_range": [-40, 40]}}
    )
    assert cfg.encoder == (16, 32, 64) and cfg.grid.x_range == (-40, 40)
    assert cfg.grid.grid_shape == (30, 500, 400)
    with pytest.raises(ConfigError, match=r"cfg\.yaml: unknown backbone keys \['chanels'\]"):
        BackboneConfig.from_dict({"chanels": 3}, source="cfg.yaml")
    with pytest.raises(ConfigError, match=r"unknown backbone\.grid keys"):
        BackboneConfig.from_dict({"grid": {"voxel": 0.1}})
    with pytest.raises(ConfigError, match="down_kernel must be 2 or 3"):
        BackboneConfig(down_kernel=4)
    with pytest.raises(ConfigError, match="multiply to the 8 z cells at stride 2"):
        # 0.4 m voxels leave 15 z cells at stride 1, 8 at stride 2: steps (3, 5) no longer fit
        BackboneConfig(grid=VoxelGridConfig(voxel_size=0.4))
    BackboneConfig(
        grid=VoxelGridConfig(voxel_size=0.4),
        p2_compress_steps=(8,),
        p2_compress_channels=(64,),
        p4_compress_steps=(4,),
    )
    with pytest.raises(ConfigError, match="whole number"):
        VoxelGridConfig(voxel_size=0.3)
    with pytest.raises(ConfigError, match="positive int"):
        BackboneConfig(conv1=0)
