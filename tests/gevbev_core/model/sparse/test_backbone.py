"""The full backbone on small clouds: output contract, BEV cell geometry, batching, training."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gevbev_core.model.config import BackboneConfig
from gevbev_core.model.sparse.backbone import Backbone
from gevbev_core.model.sparse.voxelize import PointBatch


def _scene(seed: int, n: int = 1500) -> tuple[np.ndarray, np.ndarray]:
    """Ground points out to 20 m, one box, a few points outside the grid (z > 3 m)."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(2.0, 20.0, n)
    a = rng.uniform(-np.pi, np.pi, n)
    xyz = np.stack([r * np.cos(a), r * np.sin(a), rng.normal(-1.9, 0.05, n)], 1)
    box = rng.uniform([5, -2, -1.8], [9, 0, -0.3], size=(n // 5, 3))
    out = np.array([[0.0, 0.0, 5.0], [60.0, 0.0, 0.0]])
    xyz = np.concatenate([xyz, box, out]).astype(np.float32)
    return xyz, rng.uniform(0, 1, len(xyz)).astype(np.float32)


def _columns(coords: list[list[int]], stride: int, dilate: bool, limit: int) -> set[tuple]:
    """Stride-`stride` sites of int (b, z, y, x) sites, by brute force per site."""
    out = set()
    for b, z, y, x in coords:
        deltas = (0, 1) if dilate else (0,)
        for dz in deltas:
            for dy in deltas:
                for dx in deltas:
                    site = ((z + dz) // stride, (y + dy) // stride, (x + dx) // stride)
                    if max(site[1:]) < limit:
                        out.add((b, *site))
    return out


def _bev(sites: set[tuple]) -> list[tuple[int, int, int]]:
    return sorted({(b, y, x) for b, _, y, x in sites})


@pytest.mark.parametrize("name", ["paper", "fast"])
def test_output_contract_and_bev_geometry(name: str) -> None:
    config = BackboneConfig.paper() if name == "paper" else BackboneConfig.fast()
    torch.manual_seed(0)
    model = Backbone(config).train()
    clouds = [_scene(1), _scene(2)]
    points = PointBatch.from_clouds(clouds)
    out = model(points)
    inside = ((points.xyz.abs()[:, :2] < 50).all(1) & (points.xyz[:, 2].abs() < 3)).nonzero()
    assert torch.equal(out.point_index, inside.reshape(-1))
    assert out.p0_points.shape == (len(out.point_index), 64)
    assert torch.equal(out.point_xyz, points.xyz[out.point_index])
    assert torch.equal(out.point_batch, points.batch_index[out.point_index])
    assert out.p2.features.shape[1] == 64 and out.p4.features.shape[1] == 64
    assert (out.p2.grid.resolution, out.p2.grid.width, out.p2.grid.origin_x) == (0.4, 250, -50)
    assert (out.p4.grid.resolution, out.p4.grid.width) == (0.8, 125)
    # BEV cells from the stride-1 voxels, by brute force: kernel-2 downsampling maps voxel i to
    # site i // 2; kernel 3 (padding 1) also activates (i + 1) // 2.
    vox = out.voxels.coords.tolist()
    dilate = config.down_kernel == 3
    s2 = _columns(vox, 2, dilate, 250)
    s4 = _columns([list(c) for c in s2], 2, dilate, 125)
    assert [tuple(c) for c in out.p2.coords.tolist()] == _bev(s2)
    assert [tuple(c) for c in out.p4.coords.tolist()] == _bev(s4)
    # every point lies in a P2 and a P4 cell of its own sample
    for bev in (out.p2, out.p4):
        cells = {tuple(c) for c in bev.coords.tolist()}
        res = bev.grid.resolution
        col = torch.floor((out.point_xyz[:, 0] + 50) / res).long()
        row = torch.floor((out.point_xyz[:, 1] + 50) / res).long()
        for b, r, c in zip(out.point_batch.tolist(), row.tolist(), col.tolist(), strict=True):
            assert (b, r, c) in cells
    # P0 = [voxel feature, point embedding]: points of one voxel share the voxel part
    pv = out.voxels.point_voxel
    first = torch.zeros(out.voxels.num_voxels, dtype=torch.long).scatter_(
        0, pv.flip(0), torch.arange(len(pv) - 1, -1, -1)
    )
    torch.testing.assert_close(out.p0_points[:, :32], out.p0_points[first[pv], :32])
    # training: every parameter gets a finite gradient
    loss = out.p0_points.square().mean() + out.p2.features.mean() + out.p4.features.mean()
    loss.backward()
    for pname, p in model.named_parameters():
        assert p.grad is not None, pname
        assert torch.isfinite(p.grad).all(), pname


def test_samples_of_a_batch_do_not_interact() -> None:
    torch.manual_seed(1)
    model = Backbone(BackboneConfig.paper())
    a, b = _scene(3), _scene(4)
    model.train()
    model(PointBatch.from_clouds([a, b]))  # non-trivial BN running statistics
    model.eval()
    with torch.no_grad():
        solo = model(PointBatch.from_clouds([a]))
        both = model(PointBatch.from_clouds([a, b]))
    m = len(solo.point_index)
    p0_solo = model.p0(solo, torch.arange(m))
    p0_both = model.p0(both, torch.arange(m))
    torch.testing.assert_close(p0_both, p0_solo, rtol=1e-4, atol=1e-4)
    for s, t in ((solo.p2, both.p2), (solo.p4, both.p4)):
        k = s.num_cells
        assert torch.equal(t.coords[:k], s.coords) and int(t.coords[k, 0]) == 1
        torch.testing.assert_close(t.features[:k], s.features, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("name", ["paper", "fast"])
def test_eval_p0_of_some_rows_equals_p0_of_all_points(name: str) -> None:
    """After an eval-mode forward P0 is computed for the rows asked for only: the same values
    as P0 of every point (built as the training forward does, in eval mode) at those rows."""
    config = BackboneConfig.paper() if name == "paper" else BackboneConfig.fast()
    torch.manual_seed(2)
    model = Backbone(config).train()
    points = PointBatch.from_clouds([_scene(5), _scene(6)])
    assert model(points).p0_points is not None  # training: every point, BN statistics
    model.eval()
    with torch.no_grad():
        out = model(points)
        assert out.p0_points is None
        voxel = model.point_voxel_features(
            out.p1_voxels, out.p2_voxels, out.voxels, out.voxels.point_voxel
        )
        every = torch.cat([voxel, out.point_embed], dim=1)
        rows = torch.randperm(len(out.point_index))[:300]
        torch.testing.assert_close(model.p0(out, rows), every[rows])
    model.train()
    with pytest.raises(RuntimeError, match="eval-mode forward"):
        model.p0(out, rows)


def test_empty_batch_gives_empty_outputs() -> None:
    model = Backbone(BackboneConfig.fast()).train()
    empty = PointBatch(
        torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, dtype=torch.int64), batch_size=2
    )
    out = model(empty)
    assert out.p0_points.shape == (0, 64)
    assert out.p2.features.shape == (0, 64) and out.p2.coords.shape == (0, 3)
    assert out.p4.features.shape == (0, 64)
    (out.p0_points.sum() + out.p2.features.sum()).backward()
