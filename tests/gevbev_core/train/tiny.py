"""The tiny model the training tests train."""

from __future__ import annotations

import dataclasses

from gevbev_core.model.gevbev import ModelConfig


def tiny_model(variant: str = "gevbev") -> ModelConfig:
    """The default model on a +-16 m grid: what the loop tests train (a step in ~1 s)."""
    config = ModelConfig.for_variant(variant)  # type: ignore[arg-type]
    grid = dataclasses.replace(config.backbone.grid, x_range=(-16.0, 16.0), y_range=(-16.0, 16.0))
    return dataclasses.replace(config, backbone=dataclasses.replace(config.backbone, grid=grid))
