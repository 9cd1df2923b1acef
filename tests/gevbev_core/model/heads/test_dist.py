"""Distribution head: expansion vs a dense reference, draws vs slow loops, loss, fields."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import Tensor

import gevbev_core.model.gevbev as gevbev_module
from gevbev_core.data.types import GridSpec
from gevbev_core.errors import ConfigError
from gevbev_core.evidential.dirichlet import entropy_uncertainty
from gevbev_core.evidential.field import EvidenceField
from gevbev_core.model.gevbev import GevBEV, ModelConfig, bf16_native
from gevbev_core.model.heads.dist import DistHeadConfig, DistOutput, DistributionHead
from gevbev_core.model.heads.dist_draw import cell_rows, gauss_draw
from gevbev_core.model.heads.dist_fields import SoftmaxField
from gevbev_core.model.sparse.compress import Sparse2D
from gevbev_core.model.sparse.conv import SparseConv2d, SparseTensor

VARIANTS = ["gevbev", "evibev", "bev"]
RES = 0.4


def make_p2(
    sites: list[tuple[int, int, int]] | Tensor,
    shape: tuple[int, int] = (30, 40),
    batch_size: int = 2,
    channels: int = 64,
    *,
    seed: int = 0,
    origin: tuple[float, float] | None = None,
    dtype: torch.dtype = torch.float32,
) -> Sparse2D:
    """A P2 on a small 0.4 m grid, rows sorted by (b, y, x), N(0, 1) features."""
    c = torch.as_tensor(sites, dtype=torch.int64).reshape(-1, 3)
    key = (c[:, 0] * shape[0] + c[:, 1]) * shape[1] + c[:, 2]
    c = c[torch.argsort(key)].to(torch.int32)
    g = torch.Generator().manual_seed(seed)
    feats = torch.randn(c.shape[0], channels, generator=g, dtype=dtype)
    ox, oy = origin if origin is not None else (-shape[1] * RES / 2, -shape[0] * RES / 2)
    grid = GridSpec(resolution=RES, width=shape[1], height=shape[0], origin_x=ox, origin_y=oy)
    return Sparse2D(SparseTensor(feats, c, shape, batch_size), grid, 2)


def random_sites(
    n: int, shape: tuple[int, int], batch_size: int, seed: int
) -> list[tuple[int, int, int]]:
    rng = np.random.default_rng(seed)
    flat = rng.choice(batch_size * shape[0] * shape[1], size=n, replace=False)
    b, rem = np.divmod(flat, shape[0] * shape[1])
    y, x = np.divmod(rem, shape[1])
    return [(int(i), int(j), int(k)) for i, j, k in zip(b, y, x, strict=True)]


def head(variant: str = "gevbev", **kw: object) -> DistributionHead:
    torch.manual_seed(1)
    return DistributionHead(DistHeadConfig(variant=variant, **kw))  # type: ignore[arg-type]


# ---------------------------------------------------------------- slow references


def dense_expanded_sites(p2: Sparse2D, kernels: tuple[int, ...]) -> set[tuple[int, int, int]]:
    """Active sites after each expanding conv: dense conv of the occupancy with a ones kernel."""
    b, h, w = p2.batch_size, *p2.tensor.spatial_shape
    occ = torch.zeros(b, 1, h, w, dtype=torch.float64)
    c = p2.coords.long()
    occ[c[:, 0], 0, c[:, 1], c[:, 2]] = 1.0
    for k in kernels:
        occ = F.conv2d(occ, torch.ones(1, 1, k, k, dtype=torch.float64), padding=k // 2) > 0
        occ = occ.to(torch.float64)
    nz = torch.nonzero(occ[:, 0] > 0)
    return {(int(i), int(j), int(k)) for i, j, k in nz.tolist()}


def dense_expansion_features(hd: DistributionHead, p2: Sparse2D) -> dict[tuple[int, ...], Tensor]:
    """The expansion in dense form (eval-mode BN): conv2d on zero-filled grids, masked to the
    active sites after every layer, LeakyReLU, BN with running statistics."""
    exp = hd.expansion
    slope = float(exp.act.negative_slope)
    b, h, w = p2.batch_size, *p2.tensor.spatial_shape
    c = p2.coords.long()
    x = torch.zeros(b, p2.features.shape[1], h, w, dtype=p2.features.dtype)
    x[c[:, 0], :, c[:, 1], c[:, 2]] = p2.features
    occ = torch.zeros(b, 1, h, w, dtype=p2.features.dtype)
    occ[c[:, 0], 0, c[:, 1], c[:, 2]] = 1.0
    for conv, bn in zip(exp.convs, exp.norms, strict=True):
        assert isinstance(conv, SparseConv2d) and isinstance(bn, torch.nn.BatchNorm1d)
        assert bn.running_mean is not None and bn.running_var is not None
        k = conv.kernel_size[0]
        weight = conv.weight.permute(0, 3, 1, 2)  # [C_out, ky, kx, C_in] -> [C_out, C_in, ky, kx]
        x = F.conv2d(x, weight, padding=k // 2)
        occ = (F.conv2d(occ, torch.ones(1, 1, k, k, dtype=occ.dtype), padding=k // 2) > 0).to(
            occ.dtype
        )
        x = F.leaky_relu(x, slope)
        mean = bn.running_mean.view(1, -1, 1, 1)
        var = bn.running_var.view(1, -1, 1, 1)
        x = (x - mean) / torch.sqrt(var + bn.eps) * bn.weight.view(1, -1, 1, 1)
        x = (x + bn.bias.view(1, -1, 1, 1)) * occ
    nz = torch.nonzero(occ[:, 0] > 0)
    return {tuple(s): x[s[0], :, s[1], s[2]] for s in nz.tolist()}


def slow_gauss(  # noqa: PLR0917 (parallel arrays of one point set)
    centers: np.ndarray,
    batch: np.ndarray,
    evidence: np.ndarray,
    sigmas: np.ndarray,
    query: np.ndarray,
    query_batch: np.ndarray,
    nu: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Double loop over queries and centres of the same sample (method.md section 4)."""
    out = np.zeros((len(query), 2))
    reached = np.zeros(len(query), bool)
    for j in range(len(query)):
        for i in range(len(centers)):
            if batch[i] != query_batch[j]:
                continue
            dx, dy = query[j] - centers[i]
            if math.hypot(dx, dy) >= nu * (1 - 1e-6):
                continue
            reached[j] = True
            for k in range(2):
                sx, sy = sigmas[i, 2 * k], sigmas[i, 2 * k + 1]
                out[j, k] += evidence[i, k] * math.exp(-0.5 * ((dx / sx) ** 2 + (dy / sy) ** 2))
    return out, reached


def slow_cell_rows(
    centers: np.ndarray, batch: np.ndarray, query: np.ndarray, query_batch: np.ndarray, s: float
) -> np.ndarray:
    out = np.full(len(query), -1)
    for j in range(len(query)):
        for i in range(len(centers)):
            same_cell = all(
                math.floor(float(centers[i, a]) / s) == math.floor(float(query[j, a]) / s)
                for a in (0, 1)
            )
            if batch[i] == query_batch[j] and same_cell:
                out[j] = i
    return out


# ---------------------------------------------------------------- configuration


@pytest.mark.parametrize(
    "kwargs",
    [
        {"variant": "gaussian"},
        {"expansion_kernels": (5, 4)},
        {"dropout": 1.0},
        {"sigma0": 0.0},
        {"nu": -1.0},
        {"channels": 0},
        {"activation": "tanh"},
        {"executor": "gpu"},
    ],
)
def test_bad_config_raises_config_error(kwargs: dict[str, object]) -> None:
    with pytest.raises(ConfigError, match="DistHeadConfig"):
        DistHeadConfig(**kwargs)  # type: ignore[arg-type]


def test_config_from_dict() -> None:
    cfg = DistHeadConfig.from_dict({"variant": "evibev", "expansion_kernels": [5, 3]})
    assert cfg.variant == "evibev" and cfg.expansion_kernels == (5, 3)
    with pytest.raises(ConfigError, match=r"heads\.yaml: unknown distribution-head keys"):
        DistHeadConfig.from_dict({"kernel": 5}, source="heads.yaml")


def test_reference_defaults_grow_by_two_metres() -> None:
    cfg = DistHeadConfig()
    assert cfg.expansion_kernels == (5, 5, 3)
    assert cfg.growth_cells * RES == pytest.approx(2.0)
    assert (cfg.nu, cfg.sigma0, cfg.dropout, cfg.num_outputs) == (2.0, 0.1, 0.5, 6)
    assert cfg.executor == "dense" and cfg.activation == "relu"


# ---------------------------------------------------------------- forward


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("training", [True, False])
def test_output_shapes_ranges_and_centres(variant: str, training: bool) -> None:
    p2 = make_p2(random_sites(25, (30, 40), 2, seed=3))
    hd = head(variant)
    out = hd(p2, training=training)
    n = len(out)
    assert out.variant == variant and out.batch_size == 2 and out.cell_size == RES
    assert out.batch.shape == (n,) and out.batch.dtype == torch.int64
    assert out.centers.shape == (n, 2) and out.centers.dtype == torch.float32
    assert 0 < n <= out.num_sites
    if variant == "bev":
        assert out.evidence is None and out.sigmas is None
        assert out.logits is not None and out.logits.shape == (n, 2)
    else:
        assert out.logits is None and out.evidence is not None
        assert out.evidence.shape == (n, 2) and bool((out.evidence >= 0).all())
        if variant == "gevbev":
            assert out.sigmas is not None and out.sigmas.shape == (n, 4)
            assert bool((out.sigmas >= 0.1 - 1e-7).all())
        else:
            assert out.sigmas is None
    # Centres are the centres of the output cells of their sample; rows sorted by (b, y, x).
    grid = p2.grid
    col = torch.floor((out.centers[:, 0].double() - grid.origin_x) / RES)
    row = torch.floor((out.centers[:, 1].double() - grid.origin_y) / RES)
    assert torch.allclose(out.centers[:, 0].double(), grid.origin_x + (col + 0.5) * RES)
    assert torch.allclose(out.centers[:, 1].double(), grid.origin_y + (row + 0.5) * RES)
    key = (out.batch * 30 + row.long()) * 40 + col.long()
    assert bool((key[1:] > key[:-1]).all())


@pytest.mark.parametrize("executor", ["sparse", "dense"])
@pytest.mark.parametrize("kernels", [(5, 5, 3), (3,), (1, 3)])
def test_expansion_grows_sites_exactly_as_dense_reference(
    kernels: tuple[int, ...], executor: str
) -> None:
    # Sites near the border too: growth is clipped to the grid.
    sites = [*random_sites(12, (30, 40), 2, seed=5), (0, 0, 0), (1, 29, 39), (1, 0, 20)]
    p2 = make_p2(sites)
    exp = head(expansion_kernels=kernels, executor=executor).expand(p2)
    got = {tuple(r) for r in exp.coords.tolist()}
    assert len(got) == exp.coords.shape[0]
    assert got == dense_expanded_sites(p2, kernels)


def test_single_site_grows_to_a_square_of_two_metres() -> None:
    p2 = make_p2([(0, 15, 20)], batch_size=1)
    exp = head().expand(p2)
    c = exp.coords.long()
    assert exp.coords.shape[0] == 11 * 11
    assert (int(c[:, 1].min()), int(c[:, 1].max())) == (10, 20)
    assert (int(c[:, 2].min()), int(c[:, 2].max())) == (15, 25)


@pytest.mark.parametrize("executor", ["sparse", "dense"])
def test_expansion_features_match_dense_reference(executor: str) -> None:
    p2 = make_p2(random_sites(20, (20, 24), 2, seed=8), (20, 24), channels=6, dtype=torch.float64)
    hd = head(in_channels=6, channels=5, executor=executor).double()
    g = torch.Generator().manual_seed(2)
    for bn in hd.expansion.norms:
        assert isinstance(bn, torch.nn.BatchNorm1d)
        assert bn.running_mean is not None and bn.running_var is not None
        bn.running_mean.copy_(torch.randn(5, generator=g, dtype=torch.float64))
        bn.running_var.copy_(torch.rand(5, generator=g, dtype=torch.float64) + 0.5)
        bn.weight.data.copy_(torch.randn(5, generator=g, dtype=torch.float64))
        bn.bias.data.copy_(torch.randn(5, generator=g, dtype=torch.float64))
    hd.eval()
    with torch.no_grad():
        exp = hd.expand(p2)
        ref = dense_expansion_features(hd, p2)
    assert len(ref) == exp.coords.shape[0]
    for site, feat in zip(exp.coords.tolist(), exp.features, strict=True):
        torch.testing.assert_close(feat, ref[tuple(site)], rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("training", [True, False])
def test_dense_executor_equals_sparse_with_same_weights(training: bool) -> None:
    p2 = make_p2(random_sites(30, (30, 40), 2, seed=12), dtype=torch.float64)
    sparse = head("gevbev", executor="sparse").double()
    dense = head("gevbev", executor="dense").double()
    dense.load_state_dict(sparse.state_dict())
    sparse.train(training)
    dense.train(training)
    outs = []
    for hd in (sparse, dense):
        f = p2.features.clone().requires_grad_(True)
        e = hd.expand(p2.replace_features(f))
        (
            e.features * torch.linspace(-1, 1, e.features.numel()).view_as(e.features)
        ).sum().backward()
        outs.append((e, f.grad, [cv.weight.grad for cv in hd.expansion.convs]))
    (es, gs, ws), (ed, gd, wd) = outs
    assert torch.equal(es.coords, ed.coords)
    torch.testing.assert_close(es.features, ed.features, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(gs, gd, rtol=1e-10, atol=1e-10)
    for a, b in zip(ws, wd, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("chunk_floats", [None, 100])
def test_dense_first_layer_backward_matches_dense_autograd_at_the_borders(
    chunk_floats: int | None, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The first layer's row-only backward against autograd through the whole dense conv,
    with sites on every edge and corner of both samples (the padded shifts), in one row chunk
    and in chunks of 1-4 rows."""
    from gevbev_core.model.heads import dist_expand
    from gevbev_core.model.heads.dist_expand import _SparseInputConv2d

    if chunk_floats is not None:
        monkeypatch.setattr(dist_expand, "_CHUNK_FLOATS", chunk_floats)

    h, w = 9, 11
    sites = [(b, y, x) for b in (0, 1) for y in (0, h - 1) for x in (0, w - 1)]
    sites += [(0, 4, 0), (1, 0, 5), (1, h - 1, 6), (0, 3, w - 1), *random_sites(20, (h, w), 2, 3)]
    p2 = make_p2(sorted(set(sites)), (h, w), channels=6, dtype=torch.float64)
    c = p2.coords.long()
    rows = (c[:, 0] * h + c[:, 1]) * w + c[:, 2]
    for k in (5, 3):
        weight = torch.randn(4, k, k, 6, dtype=torch.float64, requires_grad=True)
        x = p2.features.clone().requires_grad_(True)
        y = _SparseInputConv2d.apply(x, weight, rows, (2, h, w))
        gy = torch.randn(y.shape, dtype=torch.float64)
        gx, gw = torch.autograd.grad((y * gy).sum(), (x, weight))
        x_ref = x.detach().clone().requires_grad_(True)
        w_ref = weight.detach().clone().requires_grad_(True)
        grid = x_ref.new_zeros((2 * h * w, 6)).index_copy(0, rows, x_ref)
        ref = (
            F.conv2d(
                grid.view(2, h, w, 6).permute(0, 3, 1, 2),
                w_ref.permute(0, 3, 1, 2),
                padding=k // 2,
            )
            .permute(0, 2, 3, 1)
            .reshape(2 * h * w, 4)
        )
        gx_ref, gw_ref = torch.autograd.grad((ref * gy).sum(), (x_ref, w_ref))
        torch.testing.assert_close(y, ref, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(gx, gx_ref, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(gw, gw_ref, rtol=1e-10, atol=1e-10)
    assert torch.autograd.gradcheck(
        lambda a, b_: _SparseInputConv2d.apply(a, b_, rows, (2, h, w)),
        (p2.features.clone().requires_grad_(True),
         torch.randn(3, 3, 3, 6, dtype=torch.float64, requires_grad=True)),
    )  # fmt: skip


@pytest.mark.skipif(not bf16_native(), reason="this CPU has no native bfloat16")
def test_bf16_head_precision_is_close_in_eval_and_unused_in_training() -> None:
    p2 = make_p2(random_sites(300, (30, 40), 2, seed=21))
    hd = head("gevbev")
    with torch.no_grad():
        for p in hd.parameters():  # non-trivial BN statistics and affine terms
            p.uniform_(0.5, 1.5)
    outs = {}
    for training in (False, True):
        hd.train(training)
        for dtype in (None, torch.bfloat16):
            hd.expansion.dense_dtype = dtype
            torch.manual_seed(0)
            outs[training, dtype] = hd.expand(p2).features.detach()
    fp32, bf16 = outs[False, None], outs[False, torch.bfloat16]
    assert bf16.dtype == torch.float32 and not torch.equal(fp32, bf16)
    # bfloat16 keeps 8 mantissa bits: products of ~2^-9 relative error, summed over 64 x 25
    # inputs per output, stay within 2 % of the feature scale.
    assert float((fp32 - bf16).abs().max()) <= 0.02 * float(fp32.abs().max())
    assert torch.equal(outs[True, None], outs[True, torch.bfloat16])


def test_set_head_precision_checks_name_and_cpu(monkeypatch: pytest.MonkeyPatch) -> None:
    model = GevBEV(ModelConfig())
    with pytest.raises(ConfigError, match="fp32 or bf16"):
        model.set_head_precision("fp16")
    monkeypatch.setattr(gevbev_module, "bf16_native", lambda: False)
    with pytest.raises(ConfigError, match="no native bfloat16"):
        model.set_head_precision("bf16")
    monkeypatch.setattr(gevbev_module, "bf16_native", lambda: True)
    model.set_head_precision("bf16")
    assert model.road_head.expansion.dense_dtype == torch.bfloat16
    assert model.object_head.expansion.dense_dtype == torch.bfloat16
    model.set_head_precision("fp32")
    assert model.road_head.expansion.dense_dtype is None


@pytest.mark.parametrize("executor", ["sparse", "dense"])
def test_samples_do_not_mix_in_the_expansion(executor: str) -> None:
    # The same cell in two samples, different features: each sample's output equals its own
    # single-sample run.
    sites = [(0, 10, 10), (0, 12, 13), (1, 10, 10)]
    p2 = make_p2(sites)
    hd = head(executor=executor).eval()
    with torch.no_grad():
        both = hd.expand(p2)
        for b in (0, 1):
            rows = p2.coords[:, 0] == b
            c = p2.coords[rows].clone()
            c[:, 0] = 0
            one = Sparse2D(SparseTensor(p2.features[rows], c, (30, 40), 1), p2.grid, 2)
            alone = hd.expand(one)
            sel = both.coords[:, 0] == b
            assert torch.equal(both.coords[sel][:, 1:], alone.coords[:, 1:])
            torch.testing.assert_close(both.features[sel], alone.features)


def test_dropout_only_in_training_and_capped() -> None:
    p2 = make_p2(random_sites(30, (30, 40), 2, seed=4))
    hd = head()
    torch.manual_seed(0)
    train = hd(p2, training=True)
    assert 0.4 < len(train) / train.num_sites < 0.6
    hd.eval()
    ev = hd(p2)
    assert len(ev) == ev.num_sites == train.num_sites
    assert len(hd(p2, training=False)) == ev.num_sites
    capped = head(max_centres=50)(p2, training=True)
    assert len(capped) == 50
    # Kept rows are a subset of the eval centres, still sorted.
    key = lambda o: set(zip(o.batch.tolist(), map(tuple, o.centers.tolist()), strict=True))  # noqa: E731
    assert key(train) <= key(ev) and key(capped) <= key(ev)


def test_wrong_input_width_raises() -> None:
    p2 = make_p2([(0, 1, 1)], channels=32)
    with pytest.raises(ValueError, match="in_channels"):
        head()(p2)


def test_cell_variants_need_cell_aligned_grid() -> None:
    p2 = make_p2([(0, 1, 1)], origin=(-7.9, -6.0))
    head("gevbev")(p2, training=False)
    with pytest.raises(ConfigError, match="whole number"):
        head("evibev")(p2, training=False)


# ---------------------------------------------------------------- draws


def _fake_output(seed: int) -> DistOutput:
    """Centres of two overlapping samples with random evidence and sigmas."""
    rng = np.random.default_rng(seed)
    sites = random_sites(60, (15, 15), 2, seed=seed)
    c = torch.tensor(sites, dtype=torch.int64)
    xy = torch.stack([(c[:, 2] + 0.5) * RES - 3.2, (c[:, 1] + 0.5) * RES - 3.2], 1).float()
    return DistOutput(
        variant="gevbev",
        batch=c[:, 0],
        centers=xy,
        evidence=torch.tensor(rng.uniform(0, 3, (60, 2)), dtype=torch.float32),
        sigmas=torch.tensor(rng.uniform(0.1, 1.2, (60, 4)), dtype=torch.float32),
        logits=None,
        batch_size=2,
        cell_size=RES,
        nu=2.0,
        num_sites=60,
    )


def _queries(seed: int, m: int = 80) -> tuple[Tensor, Tensor]:
    rng = np.random.default_rng(seed)
    q = rng.uniform(-6.0, 6.0, (m, 2))
    q[:6] = [[0.0, 0.0], [0.4, -0.8], [-3.0, 2.8], [2.0, 2.0], [40.0, 0.0], [-1.2, 0.4]]
    qb = rng.integers(0, 2, m)
    return torch.tensor(q, dtype=torch.float32), torch.tensor(qb, dtype=torch.int64)


def test_gauss_draw_matches_slow_loop_per_sample() -> None:
    out = _fake_output(11)
    q, qb = _queries(12)
    assert out.evidence is not None and out.sigmas is not None
    got, reached = gauss_draw(out.centers, out.batch, out.evidence, out.sigmas, q, qb, 2.0)
    want, want_reached = slow_gauss(
        out.centers.numpy().astype(np.float64),
        out.batch.numpy(),
        out.evidence.numpy().astype(np.float64),
        out.sigmas.numpy().astype(np.float64),
        q.numpy().astype(np.float64),
        qb.numpy(),
        2.0,
    )
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(reached.numpy(), want_reached)
    assert not bool(reached[4])  # 40 m away


def test_cell_rows_matches_slow_loop_including_cell_edges() -> None:
    out = _fake_output(13)
    q, qb = _queries(14)
    # Queries exactly on cell edges and at centres.
    edge = out.centers[:10] + torch.tensor([0.2, -0.2])
    q = torch.cat([q, edge, out.centers[10:20]])
    qb = torch.cat([qb, out.batch[:10], out.batch[10:20]])
    got = cell_rows(out.centers, out.batch, q, qb, RES)
    want = slow_cell_rows(out.centers.numpy(), out.batch.numpy(), q.numpy(), qb.numpy(), RES)
    np.testing.assert_array_equal(got.numpy(), want)
    assert torch.equal(got[-10:], torch.arange(10, 20))


def test_draws_of_nothing() -> None:
    z2, zi = torch.zeros(0, 2), torch.zeros(0, dtype=torch.int64)
    q, qb = _queries(1, 8)
    ev, reached = gauss_draw(z2, zi, z2, torch.zeros(0, 4), q, qb, 2.0)
    assert ev.shape == (8, 2) and not bool(ev.any()) and not bool(reached.any())
    assert torch.equal(cell_rows(z2, zi, q, qb, RES), torch.full((8,), -1))
    out = _fake_output(2)
    assert cell_rows(out.centers, out.batch, z2, zi, RES).shape == (0,)


# ---------------------------------------------------------------- loss


def _targets(out: DistOutput, seed: int, m: int = 200) -> tuple[Tensor, Tensor, Tensor]:
    g = torch.Generator().manual_seed(seed)
    rows = torch.randint(0, len(out), (m,), generator=g)
    xy = out.centers[rows] + 0.6 * torch.randn(m, 2, generator=g)
    labels = (xy[:, 0] < 0).to(torch.int64)
    labels[::7] = -1
    return xy, labels, out.batch[rows]


@pytest.mark.parametrize("variant", VARIANTS)
def test_loss_is_finite_and_reaches_every_head(variant: str) -> None:
    p2 = make_p2(random_sites(25, (30, 40), 2, seed=3))
    p2 = p2.replace_features(p2.features.requires_grad_(True))
    hd = head(variant)
    out = hd(p2, training=True)
    xy, labels, batch = _targets(out, 0)
    loss, terms = hd.loss(out, xy, labels, batch, epoch=10)
    assert math.isfinite(loss.item()) and loss.item() > 0
    assert terms["n_targets"] == float((labels >= 0).sum())
    assert 0 < terms["n_used"] <= terms["n_targets"]
    assert 0.0 <= terms["accuracy"] <= 1.0
    if variant == "bev":
        assert math.isnan(terms["zero_evidence"])
    else:
        assert out.evidence is not None
        dead = float((out.evidence.amax(dim=1) == 0).float().mean())
        assert terms["zero_evidence"] == pytest.approx(dead)
    loss.backward()
    grad = hd.fc2.weight.grad
    assert grad is not None
    assert bool(grad[:2].abs().sum() > 0)  # evidence / logits
    if variant == "gevbev":
        assert bool(grad[2:6].abs().sum(dim=1).gt(0).all())  # every std term
    for conv in hd.expansion.convs:
        assert isinstance(conv, SparseConv2d)
        assert conv.weight.grad is not None and bool(conv.weight.grad.abs().sum() > 0)
    assert p2.features.grad is not None and bool(p2.features.grad.abs().sum() > 0)


@pytest.mark.parametrize("variant", VARIANTS)
def test_unobserved_targets_do_not_change_the_loss(variant: str) -> None:
    p2 = make_p2(random_sites(25, (30, 40), 2, seed=3))
    hd = head(variant).eval()
    out = hd(p2)
    xy, labels, batch = _targets(out, 1)
    base, terms = hd.loss(out, xy, labels, batch, epoch=3)
    far = torch.tensor([[60.0, 0.0], [0.0, -70.0], [1e6, 1e6]])
    more, terms2 = hd.loss(
        out,
        torch.cat([xy, far]),
        torch.cat([labels, torch.tensor([1, 0, 1])]),
        torch.cat([batch, torch.tensor([0, 1, 1])]),
        epoch=3,
    )
    torch.testing.assert_close(more, base)
    assert terms2["n_targets"] == terms["n_targets"] + 3
    assert terms2["n_used"] == terms["n_used"]


def test_loss_matches_edl_of_slow_draw() -> None:
    """The gevbev loss is the EDL MSE loss of the slow double-loop draw at the reached targets."""
    p2 = make_p2(random_sites(10, (30, 40), 2, seed=6))
    hd = head("gevbev").eval()
    out = hd(p2)
    xy, labels, batch = _targets(out, 2, m=60)
    loss, _ = hd.loss(out, xy, labels, batch, epoch=25, annealing_epochs=50)
    assert out.evidence is not None and out.sigmas is not None
    ev, reached = slow_gauss(
        out.centers.numpy().astype(np.float64),
        out.batch.numpy(),
        out.evidence.detach().numpy().astype(np.float64),
        out.sigmas.detach().numpy().astype(np.float64),
        xy.numpy().astype(np.float64),
        batch.numpy(),
        2.0,
    )
    keep = reached & (labels.numpy() >= 0)
    e, y = ev[keep], labels.numpy()[keep]
    alpha = e + 1
    s = alpha.sum(1, keepdims=True)
    p = alpha / s
    onehot = np.stack([y == 1, y != 1], 1).astype(np.float64)
    mse = ((onehot - p) ** 2 + p * (1 - p) / (s + 1)).sum(1)
    at = onehot + (1 - onehot) * alpha
    st = at.sum(1)
    lg = np.vectorize(math.lgamma)
    dg = torch.special.digamma
    kl = lg(st) - lg(at).sum(1) - math.lgamma(2.0)
    kl += ((at - 1) * (dg(torch.tensor(at)) - dg(torch.tensor(st))[:, None]).numpy()).sum(1)
    want = float((mse + 0.5 * kl).mean())
    assert loss.item() == pytest.approx(want, rel=1e-5)


def test_bad_targets_raise() -> None:
    p2 = make_p2([(0, 1, 1)])
    hd = head()
    out = hd(p2, training=False)
    xy, lab, b = torch.zeros(3, 2), torch.zeros(3, dtype=torch.int64), torch.zeros(3).long()
    with pytest.raises(ValueError, match=r"\[M, 2\]"):
        hd.loss(out, torch.zeros(3, 3), lab, b, epoch=0)
    with pytest.raises(ValueError, match="target_batch must lie"):
        hd.loss(out, xy, lab, b + 2, epoch=0)
    with pytest.raises(ValueError, match="must be int"):
        hd.loss(out, xy, lab.float(), b, epoch=0)


def _half_plane_case() -> tuple[Sparse2D, Tensor, Tensor, Tensor]:
    """Sites of a 24 x 24 grid (ring-like gaps), road (label 1) where x < 0; the P2 features
    say which side a site is on, with noise."""
    sites = [(b, y, x) for b in (0, 1) for y in range(0, 24, 3) for x in range(0, 24, 2)]
    p2 = make_p2(sites, (24, 24), channels=8)
    side = (p2.cell_centers()[:, 0] < 0).float() * 2 - 1
    feats = p2.features.clone()
    feats[:, 0] = side * 2.0
    p2 = p2.replace_features(feats)
    g = torch.Generator().manual_seed(7)
    xy = torch.rand(600, 2, generator=g) * 8.8 - 4.4
    xy = xy[xy[:, 0].abs() > 0.4]
    batch = torch.randint(0, 2, (xy.shape[0],), generator=g)
    return p2, xy, (xy[:, 0] < 0).to(torch.int64), batch


@pytest.mark.parametrize("variant", VARIANTS)
def test_training_separates_a_half_plane(variant: str) -> None:
    p2, xy, labels, batch = _half_plane_case()
    # One kernel-3 expansion layer keeps each step at a few ms; growth (0.4 m) closes the gaps.
    hd = head(variant, in_channels=8, channels=16, hidden=16, expansion_kernels=(3,))
    opt = torch.optim.Adam(hd.parameters(), lr=0.02)
    torch.manual_seed(3)
    hd.train()
    losses = []
    for _ in range(25):
        out = hd(p2)
        loss, _ = hd.loss(out, xy, labels, batch, epoch=5)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:3])
    hd.eval()
    with torch.no_grad():
        fields: list[EvidenceField] | list[SoftmaxField] = hd.to_fields(hd(p2), ["cav0", "cav1"])
    for b in range(2):
        fld = fields[b]
        q = xy[batch == b].numpy()
        lab = labels[batch == b].numpy()
        if isinstance(fld, SoftmaxField):
            p, u, obs = fld.draw_observed(q)
            fg = p[:, 0] > p[:, 1]
            cells = u < 1  # queries whose cell holds a centre
            assert obs.all()
        else:
            e = fld.draw(q)
            fg = e[:, 0] > e[:, 1]
            cells = e.sum(1) > 0
        acc = (fg[cells] == (lab[cells] == 1)).mean()
        assert acc > 0.9, (variant, b, acc)


# ---------------------------------------------------------------- fields


@pytest.mark.parametrize("variant", ["gevbev", "evibev"])
def test_fields_draw_equals_torch_draw_in_eval(variant: str) -> None:
    p2 = make_p2(random_sites(25, (30, 40), 2, seed=9))
    hd = head(variant).eval()
    with torch.no_grad():
        out = hd(p2)
    fields = hd.to_fields(out, ["a", "b"])
    assert [f.frame_id for f in fields] == ["a", "b"]
    assert sum(len(f) for f in fields) == len(out)
    xy, _, batch = _targets(out, 4, m=300)
    assert out.evidence is not None
    if variant == "gevbev":
        assert out.sigmas is not None
        drawn, _ = gauss_draw(out.centers, out.batch, out.evidence, out.sigmas, xy, batch, 2.0)
    else:
        rows = cell_rows(out.centers, out.batch, xy, batch, RES)
        drawn = torch.where((rows >= 0)[:, None], out.evidence[rows.clamp(min=0)], 0.0)
    for b, fld in enumerate(fields):
        assert isinstance(fld, EvidenceField)
        assert (fld.sigmas is None) == (variant == "evibev")
        sel = batch == b
        np.testing.assert_allclose(
            fld.draw(xy[sel].numpy()), drawn[sel].numpy(), rtol=1e-5, atol=1e-5
        )


def test_bev_fields_give_softmax_and_entropy() -> None:
    p2 = make_p2(random_sites(25, (30, 40), 2, seed=9))
    hd = head("bev").eval()
    with torch.no_grad():
        out = hd(p2)
    fields = hd.to_fields(out, ["a", "b"])
    xy, _, batch = _targets(out, 5, m=300)
    rows = cell_rows(out.centers, out.batch, xy, batch, RES)
    assert out.logits is not None
    probs = torch.softmax(out.logits.double(), 1)[rows.clamp(min=0)].numpy()
    for b, fld in enumerate(fields):
        assert isinstance(fld, SoftmaxField)
        sel = (batch == b).numpy()
        p, u = fld.draw(xy.numpy()[sel])
        has = rows.numpy()[sel] >= 0
        np.testing.assert_allclose(p[has], probs[sel][has], atol=1e-6)
        np.testing.assert_allclose(u[has], entropy_uncertainty(probs[sel][has]), atol=1e-5)
        assert (p[~has] == 0.5).all() and (u[~has] == 1.0).all()


def test_softmax_field_cells_observed_and_raster() -> None:
    fld = SoftmaxField(
        np.array([[0.2, 0.2], [1.0, 0.2]], np.float32),
        np.array([[0.9, 0.1], [0.5, 0.5]], np.float32),
        "ego",
        nu=1.0,
    )
    p, u, obs = fld.draw_observed(np.array([[0.1, 0.3], [1.1, 0.1], [0.5, 0.2], [5.0, 5.0]]))
    np.testing.assert_allclose(p, [[0.9, 0.1], [0.5, 0.5], [0.5, 0.5], [0.5, 0.5]])
    want_u = -(0.9 * math.log(0.9) + 0.1 * math.log(0.1)) / math.log(2)
    np.testing.assert_allclose(u, [want_u, 1.0, 1.0, 1.0], rtol=1e-6)
    np.testing.assert_array_equal(obs, [True, True, True, False])
    idx, pr, ur = fld.rasterize(GridSpec(0.4, 10, 10, -2.0, -2.0))
    assert idx.dtype == np.uint32 and len(idx) == len(pr) == len(ur) > 0
    with pytest.raises(ValueError, match="sum to 1"):
        SoftmaxField(np.zeros((1, 2), np.float32), np.array([[0.5, 0.6]], np.float32), "x")
    assert len(SoftmaxField.empty("x").draw(np.zeros((3, 2)))[0]) == 3


def test_to_fields_needs_one_frame_id_per_sample() -> None:
    hd = head().eval()
    out = hd(make_p2([(0, 1, 1)]))
    with pytest.raises(ValueError, match="one frame id per sample"):
        hd.to_fields(out, ["only-one"])


# ---------------------------------------------------------------- empty input


@pytest.mark.parametrize("executor", ["sparse", "dense"])
@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("training", [True, False])
def test_zero_sites(variant: str, training: bool, executor: str) -> None:
    p2 = make_p2(torch.zeros(0, 3, dtype=torch.int64))
    hd = head(variant, executor=executor)
    hd.train(training)
    out = hd(p2)
    assert len(out) == 0 and out.num_sites == 0
    assert out.scores().shape == (0, 2)
    xy, lab, b = torch.randn(4, 2), torch.ones(4, dtype=torch.int64), torch.tensor([0, 1, 1, 0])
    loss, terms = hd.loss(out, xy, lab, b, epoch=1)
    assert loss.item() == 0.0 and terms["n_used"] == 0 and math.isnan(terms["accuracy"])
    loss.backward()
    loss0, _ = hd.loss(out, torch.zeros(0, 2), lab[:0], b[:0], epoch=1)
    assert loss0.item() == 0.0
    fields = hd.to_fields(out, ["a", "b"])
    assert [len(f) for f in fields] == [0, 0]
    if variant == "bev":
        assert isinstance(fields[0], SoftmaxField)
        assert (fields[0].draw(np.zeros((2, 2)))[1] == 1).all()
    else:
        assert isinstance(fields[0], EvidenceField)
        assert not fields[0].draw(np.zeros((2, 2))).any()
    # BN running statistics stay finite after an empty training batch.
    for bn in hd.expansion.norms:
        assert isinstance(bn, torch.nn.BatchNorm1d) and bn.running_mean is not None
        assert bool(torch.isfinite(bn.running_mean).all())


def test_one_kept_centre_in_training() -> None:
    # BN cannot take batch statistics of one row: the head falls back to running statistics.
    hd = head(max_centres=1, dropout=0.0)
    out = hd(make_p2([(0, 3, 3)]), training=True)
    assert len(out) == 1
    labels = torch.ones(1, dtype=torch.int64)
    loss, terms = hd.loss(out, out.centers.detach(), labels, out.batch, epoch=1)
    assert terms["n_used"] == 1 and math.isfinite(loss.item())
    loss.backward()


def test_fields_refuse_dropped_centres_and_wrong_kind() -> None:
    p2 = make_p2(random_sites(10, (30, 40), 2, seed=1))
    hd = head()
    with pytest.raises(ValueError, match="eval mode"):
        hd.to_fields(hd(p2, training=True), ["a", "b"])
    out = hd(p2, training=False)
    with pytest.raises(ValueError, match="to_evidence_fields"):
        hd.to_softmax_fields(out, ["a", "b"])
    assert len(hd.to_evidence_fields(out, ["a", "b"])) == 2


def test_gauss_draw_gradients_match_finite_differences() -> None:
    out = _fake_output(21)
    q, qb = _queries(22, 30)
    assert out.evidence is not None and out.sigmas is not None
    ev = out.evidence.double().requires_grad_(True)
    sg = out.sigmas.double().requires_grad_(True)

    def draw(e: Tensor, s: Tensor) -> Tensor:
        return gauss_draw(out.centers, out.batch, e, s, q, qb, 2.0)[0]

    assert torch.autograd.gradcheck(draw, (ev, sg), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("executor", ["sparse", "dense"])
def test_one_and_two_threads_agree(executor: str) -> None:
    p2 = make_p2(random_sites(40, (30, 40), 2, seed=17), dtype=torch.float64)
    hd = head("gevbev", executor=executor).double().eval()
    before = torch.get_num_threads()
    results = []
    try:
        for threads in (1, 2, 2):
            torch.set_num_threads(threads)
            with torch.no_grad():
                out = hd(p2)
            assert out.evidence is not None and out.sigmas is not None
            results.append((out.centers, out.evidence, out.sigmas))
    finally:
        torch.set_num_threads(before)
    for other in results[1:]:
        for a, b in zip(results[0], other, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
