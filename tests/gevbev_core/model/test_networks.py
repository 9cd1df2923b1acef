"""The named networks: each builds and round-trips through a checkpoint; lite's BEV maps have
the default's cell sizes from 0.4 m voxels, and its two heads share one expansion, computed
once, equal to each head expanding on its own."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from gevbev_core.errors import ConfigError
from gevbev_core.model.checkpoint import load_checkpoint, save_checkpoint
from gevbev_core.model.gevbev import GevBEV
from gevbev_core.model.networks import NETWORKS, network_config
from gevbev_core.model.sparse.voxelize import PointBatch


def _cloud(n: int = 4000, seed: int = 0) -> PointBatch:
    rng = np.random.default_rng(seed)
    xyz = np.c_[rng.uniform(-30, 30, (n, 2)), rng.uniform(-2.5, 1.0, n)].astype(np.float32)
    return PointBatch(
        torch.from_numpy(xyz),
        torch.from_numpy(rng.uniform(0, 1, n).astype(np.float32)),
        torch.zeros(n, dtype=torch.int64),
        1,
    )


@pytest.mark.parametrize("name", NETWORKS)
def test_networks_round_trip_through_a_checkpoint(name: str, tmp_path: Path) -> None:
    config = network_config(name, "evibev")
    assert config.variant == "evibev"
    torch.manual_seed(0)
    model = GevBEV(config)
    save_checkpoint(
        tmp_path / "m.pt", {"model_config": config.to_dict(), "model": model.state_dict()}
    )
    again, _ = load_checkpoint(tmp_path / "m.pt")
    assert again.config == config


def test_lite_keeps_the_bev_cells_and_shares_the_expansion() -> None:
    torch.manual_seed(1)
    lite = GevBEV(network_config("lite")).eval()
    assert lite.object_head.expansion is lite.road_head.expansion
    points = _cloud()
    with torch.no_grad():
        out = lite(points)
        fast = GevBEV(network_config("fast")).eval()(points)
        assert out.backbone.p2.grid == fast.backbone.p2.grid  # 0.4 m map cells
        assert out.backbone.p4.grid == fast.backbone.p4.grid  # 0.8 m detection cells
        road_alone = lite.road_head(out.backbone.p2)  # its own expansion pass
        obj_alone = lite.object_head(out.backbone.p2)
    torch.testing.assert_close(out.road.evidence, road_alone.evidence)
    torch.testing.assert_close(out.object.sigmas, obj_alone.sigmas)
    assert out.road.num_sites > 0 and out.det.anchors.shape[0] == out.backbone.p4.num_cells


def test_unknown_network_is_refused() -> None:
    with pytest.raises(ConfigError, match="network must be one of"):
        network_config("huge")
