"""Point features and voxelization against per-point loop references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gevbev_core.model.config import VoxelGridConfig
from gevbev_core.model.sparse.voxelize import (
    PointBatch,
    VoxelEncoder,
    point_features,
    voxel_mean,
    voxelize,
)

GRID = VoxelGridConfig(voxel_size=0.5, x_range=(-4.0, 4.0), y_range=(-3.0, 3.0), z_range=(-1, 1))


def _cloud(n: int, seed: int, batch_size: int = 2) -> PointBatch:
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([-5, -4, -1.5], [5, 4, 1.5], size=(n, 3))
    # exact borders and special values: the lower border is inside, the upper one outside
    xyz[:4] = [[-4.0, -3.0, -1.0], [4.0, 0.0, 0.0], [0.0, 3.0, 0.0], [0.5, 0.5, 0.5]]
    xyz[4] = [np.nan, 0.0, 0.0]
    inten = rng.uniform(0, 1, size=n)
    batch = rng.integers(0, batch_size, size=n)
    return PointBatch(
        torch.tensor(xyz, dtype=torch.float32),
        torch.tensor(inten, dtype=torch.float32),
        torch.tensor(batch, dtype=torch.int64),
        batch_size,
    )


def test_point_features_match_per_point_formula() -> None:
    rng = np.random.default_rng(0)
    xyz = rng.normal(0, 10, size=(50, 3)).astype(np.float32)
    xyz[0] = [0.0, 0.0, 1.0]  # on the z axis: theta = 0
    inten = rng.uniform(0, 1, size=50).astype(np.float32)
    inten[1] = -1.0  # free-space point
    f = point_features(xyz, inten)
    assert f.dtype == torch.float32 and f.shape == (50, 7)
    for i in range(50):
        x, y, z = (float(v) for v in xyz[i])
        th = math.atan2(y, x)
        ref = [x, y, z, math.hypot(x, y), math.cos(th), math.sin(th), float(inten[i])]
        np.testing.assert_allclose(f[i].numpy(), ref, rtol=1e-5, atol=1e-5)
    assert point_features(np.zeros((0, 3)), np.zeros(0)).shape == (0, 7)


def test_voxelize_matches_loop_reference() -> None:
    pts = _cloud(400, seed=1)
    vox = voxelize(pts, GRID)
    nz, ny, nx = GRID.grid_shape
    assert (nz, ny, nx) == (4, 12, 16)
    ref: dict[tuple[int, int, int, int], list[int]] = {}
    for i, ((x, y, z), b) in enumerate(
        zip(pts.xyz.tolist(), pts.batch_index.tolist(), strict=True)
    ):
        if not all(math.isfinite(v) for v in (x, y, z)):
            continue
        cx = math.floor((x - GRID.x_range[0]) / GRID.voxel_size)
        cy = math.floor((y - GRID.y_range[0]) / GRID.voxel_size)
        cz = math.floor((z - GRID.z_range[0]) / GRID.voxel_size)
        if 0 <= cx < nx and 0 <= cy < ny and 0 <= cz < nz:
            ref.setdefault((b, cz, cy, cx), []).append(i)
    keys = sorted(ref)
    assert vox.coords.dtype == torch.int32
    assert [tuple(c) for c in vox.coords.tolist()] == keys
    assert vox.num_points.tolist() == [len(ref[k]) for k in keys]
    kept = sorted(i for k in keys for i in ref[k])
    assert vox.point_index.tolist() == kept
    assert 0 in kept and 1 not in kept and 2 not in kept and 4 not in kept
    for p, v in zip(vox.point_index.tolist(), vox.point_voxel.tolist(), strict=True):
        assert p in ref[keys[v]]


def test_voxel_mean_matches_loop() -> None:
    pts = _cloud(300, seed=2)
    vox = voxelize(pts, GRID)
    values = torch.randn(vox.point_voxel.shape[0], 3, dtype=torch.float64)
    mean = voxel_mean(values, vox.point_voxel, vox.num_points)
    for v in range(vox.num_voxels):
        rows = (vox.point_voxel == v).nonzero().reshape(-1)
        torch.testing.assert_close(mean[v], values[rows].mean(0))


def test_voxel_encoder_is_paper_eq_1_2() -> None:
    pts = _cloud(300, seed=3)
    vox = voxelize(pts, GRID)
    idx = vox.point_index
    f = point_features(pts.xyz[idx], pts.intensity[idx]).double()
    enc = VoxelEncoder(7, (8, 6)).double().eval()
    tensor, embed = enc(f, vox)
    assert tensor.features.shape == (vox.num_voxels, 6) and embed.shape == (len(idx), 6)
    assert tensor.coords is vox.coords
    for v in range(0, vox.num_voxels, 7):
        rows = (vox.point_voxel == v).nonzero().reshape(-1)
        fv = f[rows]
        emb = enc.mlp(torch.cat([fv, fv - fv.mean(0, keepdim=True)], dim=1))
        torch.testing.assert_close(embed[rows], emb)
        torch.testing.assert_close(tensor.features[v], emb.mean(0))


def test_empty_cloud() -> None:
    pts = PointBatch(
        torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, dtype=torch.int64), batch_size=1
    )
    vox = voxelize(pts, GRID)
    assert vox.num_voxels == 0 and vox.coords.shape == (0, 4)
    tensor, embed = VoxelEncoder().train()(point_features(pts.xyz, pts.intensity), vox)
    assert tensor.features.shape == (0, 32) and embed.shape == (0, 32)


def test_point_batch_from_clouds_and_validation() -> None:
    a = np.zeros((3, 3), np.float32)
    b = np.ones((2, 3), np.float32)
    batch = PointBatch.from_clouds([(a, np.zeros(3)), (b, np.ones(2))])
    assert batch.batch_index.tolist() == [0, 0, 0, 1, 1] and batch.batch_size == 2
    with pytest.raises(ValueError, match="batch_index"):
        PointBatch(torch.zeros(2, 3), torch.zeros(2), torch.tensor([0, 2]), batch_size=2)
    with pytest.raises(ValueError, match="xyz"):
        PointBatch(torch.zeros(2, 2), torch.zeros(2), torch.tensor([0, 0]), batch_size=1)
