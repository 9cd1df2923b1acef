"""Our sparse convs against dense torch convs (values and gradients) and across thread counts."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import pytest
import torch
from torch import Tensor

from gevbev_core.model.sparse.conv import (
    IndicePairs,
    SparseConv2d,
    SparseConv3d,
    SparseInverseConv2d,
    SparseInverseConv3d,
    SparseTensor,
    SubMConv2d,
    SubMConv3d,
    conv_output_shape,
    ensure_spconv_cpu_patched,
    get_indice_pairs,
    sparse_conv_features,
)
from tests.gevbev_core.model.reference import (
    dense_conv,
    dense_conv_transpose,
    gather,
    random_sites,
    receptive_sites,
)

SHAPE3 = (10, 40, 40)
SHAPE2 = (60, 60)


@pytest.fixture(params=["spconv", "torch"])
def pair_builder(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Every test using it runs with spconv's pairs and with pairs_torch's (CUDA's path)."""
    from gevbev_core.model.sparse import conv

    builder = str(request.param)
    monkeypatch.setattr(conv, "_use_torch_pairs", lambda coords: builder == "torch")
    return builder


@contextmanager
def threads(n: int) -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _grads(out: Tensor, inputs: list[Tensor], seed: int) -> list[Tensor]:
    g = torch.Generator().manual_seed(seed)
    upstream = torch.randn(out.shape, generator=g, dtype=out.dtype)
    return list(torch.autograd.grad((out * upstream).sum(), inputs))


def _leaf(x: SparseTensor) -> SparseTensor:
    return x.replace_features(x.features.detach().clone().requires_grad_(True))


def _check_regular(conv: SparseConv3d | SparseConv2d | SubMConv3d | SubMConv2d, x: SparseTensor):
    conv = conv.double()
    x = _leaf(x)
    y = conv(x)
    if conv.subm:
        padding = tuple(k // 2 for k in conv.kernel_size)
        assert y.coords is x.coords and y.spatial_shape == x.spatial_shape
    else:
        padding = conv.padding
        assert y.spatial_shape == conv_output_shape(
            x.spatial_shape, conv.kernel_size, conv.stride, padding, conv.dilation
        )
        expected = receptive_sites(
            x.coords,
            x.spatial_shape,
            x.batch_size,
            ksize=conv.kernel_size,
            stride=conv.stride,
            padding=padding,
            out_shape=y.spatial_shape,
        )
        got = {tuple(c) for c in y.coords.tolist()}
        assert got == expected
        assert len(got) == y.num_sites  # unique rows
    w = conv.weight
    dense = dense_conv(
        x.features,
        x.coords,
        x.spatial_shape,
        x.batch_size,
        w,
        stride=conv.stride,
        padding=padding,
        out_shape=y.spatial_shape,
    )
    ref = gather(dense, y.coords)
    torch.testing.assert_close(y.features, ref, rtol=1e-10, atol=1e-10)
    ours = _grads(y.features, [x.features, w], seed=7)
    theirs = _grads(ref, [x.features, w], seed=7)
    for a, b in zip(ours, theirs, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize(
    "make",
    [
        lambda: SubMConv3d(4, 5, 3),
        lambda: SparseConv3d(4, 5, 3, stride=2, padding=1),
        lambda: SparseConv3d(4, 5, 2, stride=2),
        lambda: SparseConv3d(4, 5, (5, 1, 1), stride=(5, 1, 1)),
        lambda: SparseConv3d(4, 5, 3, stride=1, padding=1),
    ],
    ids=["subm3", "down-k3", "down-k2", "height-5", "expand3d"],
)
def test_conv3d_matches_dense_reference(
    make: Callable[[], SparseConv3d], pair_builder: str
) -> None:
    x = random_sites(2500, SHAPE3, 2, seed=1)
    _check_regular(make(), x)


@pytest.mark.parametrize(
    "make",
    [
        lambda: SubMConv2d(4, 5, 3),
        lambda: SparseConv2d(4, 5, 5, stride=1, padding=2),
        lambda: SparseConv2d(4, 5, 3, stride=1, padding=1),
        lambda: SparseConv2d(4, 5, 3, stride=2, padding=1),
    ],
    ids=["subm3", "expand5", "expand3", "down-k3"],
)
def test_conv2d_matches_dense_reference(
    make: Callable[[], SparseConv2d], pair_builder: str
) -> None:
    x = random_sites(600, SHAPE2, 2, seed=2)
    _check_regular(make(), x)


def test_expanding_conv2d_grows_sites_by_the_kernel_radius(pair_builder: str) -> None:
    x = random_sites(1, (20, 20), 1, seed=0)
    x = SparseTensor(x.features, torch.tensor([[0, 0, 10]], dtype=torch.int32), (20, 20), 1)
    y = SparseConv2d(4, 2, 5, stride=1, padding=2).double()(x)
    # a 5 x 5 square around (0, 10), clipped at row 0: rows 0..2, cols 8..12
    assert {tuple(c) for c in y.coords.tolist()} == {
        (0, r, c) for r in range(3) for c in range(8, 13)
    }


@pytest.mark.parametrize(
    ("ndim", "kernel", "padding"),
    [(3, 3, 1), (3, 2, 0), (2, 3, 1), (2, 2, 0)],
)
def test_inverse_conv_matches_dense_transposed_conv(
    ndim: int, kernel: int, padding: int, pair_builder: str
) -> None:
    shape = SHAPE3 if ndim == 3 else SHAPE2
    x = random_sites(2000 if ndim == 3 else 600, shape, 2, seed=3)
    down_cls = SparseConv3d if ndim == 3 else SparseConv2d
    inv_cls = SparseInverseConv3d if ndim == 3 else SparseInverseConv2d
    down = down_cls(4, 6, kernel, stride=2, padding=padding, indice_key="d").double()
    inv = inv_cls(6, 3, kernel, indice_key="d").double()
    coarse = _leaf(down(x))
    y = inv(coarse)
    assert y.coords is x.coords and y.spatial_shape == x.spatial_shape
    dense = dense_conv_transpose(
        coarse.features,
        coarse.coords,
        coarse.spatial_shape,
        x.batch_size,
        inv.weight,
        stride=(2,) * ndim,
        padding=(padding,) * ndim,
        out_shape=x.spatial_shape,
    )
    ref = gather(dense, x.coords)
    torch.testing.assert_close(y.features, ref, rtol=1e-10, atol=1e-10)
    ours = _grads(y.features, [coarse.features, inv.weight], seed=9)
    theirs = _grads(ref, [coarse.features, inv.weight], seed=9)
    for a, b in zip(ours, theirs, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def _run_chain(x: SparseTensor, convs: list[torch.nn.Module]) -> tuple[Tensor, list[Tensor]]:
    x = _leaf(x)
    y = x
    for conv in convs:
        y = conv(y)
        y = y.replace_features(torch.nn.functional.leaky_relu(y.features, 0.1))
    params = [x.features] + [c.weight for c in convs]
    return y.features.detach(), _grads(y.features, params, seed=11)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_one_and_two_threads_agree(dtype: torch.dtype) -> None:
    # spconv's own CPU kernels differ by up to 30 % here; torch's must agree to rounding.
    torch.manual_seed(0)
    x = random_sites(4000, (12, 60, 60), 2, seed=5, channels=16, dtype=dtype)
    convs: list[torch.nn.Module] = [
        SubMConv3d(16, 32, 3, indice_key="s1"),
        SparseConv3d(32, 32, 3, stride=2, padding=1, indice_key="d2"),
        SubMConv3d(32, 32, 3, indice_key="s2"),
        SparseInverseConv3d(32, 16, 3, indice_key="d2"),
        SubMConv3d(16, 16, 3, indice_key="s1"),
    ]
    convs = [c.to(dtype) for c in convs]
    with threads(1):
        out1, grads1 = _run_chain(x, convs)
    with threads(2):
        out2, grads2 = _run_chain(x, convs)
        out2b, _ = _run_chain(x, convs)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(out1, out2, rtol=tol, atol=tol)
    torch.testing.assert_close(out2, out2b, rtol=0, atol=0)
    for a, b in zip(grads1, grads2, strict=True):
        torch.testing.assert_close(a, b, rtol=tol, atol=tol)


def test_inference_path_matches_autograd_path() -> None:
    # Without autograd the executor reuses buffers (out= ops): same numbers, any thread count.
    torch.manual_seed(1)
    x = random_sites(3000, (12, 60, 60), 2, seed=8, channels=16)
    convs: list[torch.nn.Module] = [
        SubMConv3d(16, 24, 3, indice_key="s1").double(),
        SparseConv3d(24, 24, 2, stride=2, indice_key="d2").double(),
        SparseInverseConv3d(24, 8, 2, indice_key="d2").double(),
    ]
    reference, _ = _run_chain(x, convs)
    for n in (1, 2):
        with threads(n), torch.no_grad():
            y = x
            for conv in convs:
                y = conv(y)
                y = y.replace_features(torch.nn.functional.leaky_relu(y.features, 0.1))
        torch.testing.assert_close(y.features, reference, rtol=1e-12, atol=1e-12)


def test_matches_spconv_single_thread_with_same_weights() -> None:
    # Cross-checks the weight layout against spconv itself and needs the CPU stream patch for
    # spconv's backward pass.
    import spconv.pytorch as spconv

    ensure_spconv_cpu_patched()
    x = random_sites(1500, SHAPE3, 2, seed=6)
    ours = SubMConv3d(4, 5, 3).double()
    theirs = spconv.SubMConv3d(4, 5, 3, bias=False).double()
    with torch.no_grad():
        theirs.weight.copy_(ours.weight)
    with threads(1):
        xa = _leaf(x)
        xb = _leaf(x)
        ya = ours(xa).features
        st = spconv.SparseConvTensor(xb.features, xb.coords, list(x.spatial_shape), x.batch_size)
        yb = theirs(st).features
        torch.testing.assert_close(ya, yb, rtol=1e-12, atol=1e-12)
        ga = _grads(ya, [xa.features, ours.weight], seed=3)
        gb = _grads(yb, [xb.features, theirs.weight], seed=3)
    for a, b in zip(ga, gb, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_patch_is_idempotent_and_returns_cpu_stream() -> None:
    import spconv.pytorch.hash as sp_hash
    import spconv.pytorch.ops as sp_ops
    import spconv.pytorch.utils as sp_utils
    from spconv.pytorch import cppcore

    ensure_spconv_cpu_patched()
    first = cppcore.get_current_stream
    ensure_spconv_cpu_patched()
    assert cppcore.get_current_stream is first
    for module in (sp_ops, sp_hash, sp_utils):
        assert module.get_current_stream is first
    if not torch.cuda.is_available():
        assert first() == 0


def test_empty_input_gives_empty_outputs_and_gradients() -> None:
    x = SparseTensor(
        torch.zeros(0, 4, dtype=torch.float64, requires_grad=True),
        torch.zeros(0, 4, dtype=torch.int32),
        SHAPE3,
        1,
    )
    down = SparseConv3d(4, 6, 3, stride=2, padding=1, indice_key="d").double()
    y = SubMConv3d(6, 6, 3).double()(down(x))
    z = SparseInverseConv3d(6, 2, 3, indice_key="d").double()(y)
    assert y.features.shape == (0, 6) and z.features.shape == (0, 2)
    z.features.sum().backward()
    assert x.features.grad is not None and x.features.grad.shape == (0, 4)
    assert down.weight.grad is not None and float(down.weight.grad.abs().sum()) == 0.0


def test_inverse_conv_without_its_forward_pairs_raises() -> None:
    x = random_sites(50, SHAPE3, 1, seed=0)
    with pytest.raises(KeyError, match="indice_key"):
        SparseInverseConv3d(4, 4, 3, indice_key="nowhere").double()(x)
    down = SparseConv3d(4, 4, 3, stride=2, padding=1, indice_key="d").double()
    down(x)
    with pytest.raises(ValueError, match="not on the sites"):
        SparseInverseConv3d(4, 4, 3, indice_key="d").double()(x)


def test_submanifold_pairs_whose_centre_is_not_the_identity_are_refused() -> None:
    # The executor runs a submanifold conv's centre offset as a dense matmul; pairs built
    # elsewhere that break that would be silently wrong, so they raise.
    x = random_sites(40, SHAPE3, 1, seed=3)
    geometry = dict(kernel_size=(3, 3, 3), stride=(1, 1, 1), padding=(1, 1, 1))
    pairs = get_indice_pairs(x.coords, 1, SHAPE3, dilation=(1, 1, 1), subm=True, **geometry)
    centre = pairs.kernel_volume // 2
    shuffled = list(pairs.out_idx)
    shuffled[centre] = torch.roll(shuffled[centre], 1)
    bad = IndicePairs(
        pairs.in_idx,
        tuple(shuffled),
        pairs.in_coords,
        pairs.out_coords,
        pairs.in_spatial_shape,
        pairs.out_spatial_shape,
        pairs.kernel_size,
        pairs.stride,
        pairs.padding,
        pairs.dilation,
        True,
    )
    weight = torch.randn(5, 3, 3, 3, 4, dtype=torch.float64)
    sparse_conv_features(x.features, weight, pairs)  # the real pairs pass
    with pytest.raises(ValueError, match="centre offset"):
        sparse_conv_features(x.features, weight, bad)


def test_output_shape_never_drops_an_input_cell() -> None:
    for n in range(1, 20):
        for k in (1, 2, 3, 5):
            for s in (1, 2, 3):
                for p in range(k // 2 + 1):
                    (out,) = conv_output_shape((n,), (k,), (s,), (p,), (1,))
                    floor_mode = max((n + 2 * p - k) // s + 1, 1)
                    covered = {o * s - p + j for o in range(out) for j in range(k)}
                    if k >= s:  # (k < s leaves strided holes whatever the extent)
                        assert set(range(n)) <= covered, (n, k, s, p, out)
                    assert out >= floor_mode
                    # minimal: one cell fewer would drop the last cell or undercut torch
                    fewer = {o * s - p + j for o in range(out - 1) for j in range(k)}
                    assert out == floor_mode or n - 1 not in fewer
