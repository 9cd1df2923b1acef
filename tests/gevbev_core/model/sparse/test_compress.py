"""Height compression against a dense reference, and BEV cell <-> metric conversions."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from gevbev_core.data.types import GridSpec
from gevbev_core.model.config import VoxelGridConfig
from gevbev_core.model.sparse.compress import (
    HeightCompression,
    Sparse2D,
    bev_grid,
    cells_to_metric,
    metric_to_cells,
)
from tests.gevbev_core.model.reference import random_sites, to_dense


def test_compression_matches_dense_reference() -> None:
    x = random_sites(1500, (15, 30, 30), 2, seed=4, channels=3)
    comp = HeightCompression(3, (3, 5), (4, 6), slope=0.1).double().eval()
    with torch.no_grad():  # non-trivial running statistics, so BN is not the identity
        for layer in comp.layers:
            layer.bn.running_mean.uniform_(-0.5, 0.5)
            layer.bn.running_var.uniform_(0.5, 2.0)
    y = comp(x)
    assert y.spatial_shape == (30, 30) and y.coords.shape[1] == 3
    # active cells: exactly the (b, y, x) columns holding a voxel
    columns = sorted({(b, yy, xx) for b, _, yy, xx in x.coords.tolist()})
    assert [tuple(c) for c in y.coords.tolist()] == columns  # sorted by (b, y, x)
    # dense: conv (k, 1, 1) / stride k, BN (eval), LeakyReLU, masked to active sites per step
    dense = to_dense(x.features, x.coords, x.spatial_shape, x.batch_size)
    active = to_dense(torch.ones(x.num_sites, 1, dtype=torch.float64), x.coords, (15, 30, 30), 2)
    for layer, step in zip(comp.layers, (3, 5), strict=True):
        w = layer.conv.weight.movedim(-1, 1)
        dense = F.conv3d(dense, w, stride=(step, 1, 1))
        active = F.max_pool3d(active, (step, 1, 1), stride=(step, 1, 1))
        dense = F.batch_norm(
            dense,
            layer.bn.running_mean,
            layer.bn.running_var,
            layer.bn.weight,
            layer.bn.bias,
            eps=layer.bn.eps,
        )
        dense = F.leaky_relu(dense, 0.1) * active
    c = y.coords.long()
    ref = dense[c[:, 0], :, 0, c[:, 1], c[:, 2]]
    torch.testing.assert_close(y.features, ref, rtol=1e-10, atol=1e-10)


def test_cell_metric_conversions() -> None:
    grid = bev_grid(VoxelGridConfig(), 2, (250, 250))
    assert grid == GridSpec(0.4, 250, 250, -50.0, -50.0)
    coords = torch.tensor([[0, 0, 0], [1, 0, 249], [0, 125, 125], [0, 10, 200]])
    xy = cells_to_metric(coords, grid)
    # col = x index (forward), row = y index (left)
    expected = [[-49.8, -49.8], [49.8, -49.8], [0.2, 0.2], [30.2, -45.8]]
    torch.testing.assert_close(xy, torch.tensor(expected), rtol=0, atol=1e-5)
    back, inside = metric_to_cells(xy, coords[:, 0], grid)
    assert inside.all() and torch.equal(back, coords.to(torch.int32))
    pts = torch.tensor([[-50.0, -50.0], [50.0, 0.0], [0.0, -50.01], [math.nan, 0.0], [0.39, 0.41]])
    cells, inside = metric_to_cells(pts, torch.zeros(5, dtype=torch.int64), grid)
    assert inside.tolist() == [True, False, False, False, True]
    assert cells[0].tolist() == [0, 0, 0] and cells[4].tolist() == [0, 126, 125]


def test_sparse2d_cell_centres_and_dense() -> None:
    x = random_sites(40, (6, 8), 2, seed=1, channels=2)
    grid = GridSpec(0.8, 8, 6, -3.2, -2.4)
    bev = Sparse2D(x, grid, stride=4)
    centres = bev.cell_centers()
    for (b, r, c), (cx, cy) in zip(x.coords.tolist(), centres.tolist(), strict=True):
        assert b in (0, 1)
        assert abs(cx - (-3.2 + (c + 0.5) * 0.8)) < 1e-5
        assert abs(cy - (-2.4 + (r + 0.5) * 0.8)) < 1e-5
    dense = bev.dense()
    assert dense.shape == (2, 2, 6, 8)
    c = x.coords.long()
    torch.testing.assert_close(dense[c[:, 0], :, c[:, 1], c[:, 2]], x.features)
    torch.testing.assert_close(dense.abs().sum(), x.features.abs().sum())  # zeros elsewhere
