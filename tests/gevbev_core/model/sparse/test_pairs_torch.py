"""pairs_torch (the GPU's pair builder) against spconv's pairs, site by site, and in a model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gevbev_core.model.sparse import conv
from gevbev_core.model.sparse.conv import IndicePairs, get_indice_pairs
from gevbev_core.model.sparse.sites import site_keys
from tests.gevbev_core.model.reference import random_sites

GEOMETRIES = {  # name: (spatial shape, kernel, stride, padding, subm)
    "subm3d": ((10, 40, 40), (3, 3, 3), (1, 1, 1), (1, 1, 1), True),
    "subm3d-dil2": ((10, 40, 40), (3, 3, 3), (1, 1, 1), (2, 2, 2), True),
    "down-k2": ((10, 40, 40), (2, 2, 2), (2, 2, 2), (0, 0, 0), False),
    "down-k3": ((11, 41, 39), (3, 3, 3), (2, 2, 2), (1, 1, 1), False),
    "height-3": ((15, 30, 30), (3, 1, 1), (2, 1, 1), (0, 0, 0), False),
    "expand3d": ((10, 40, 40), (3, 3, 3), (1, 1, 1), (1, 1, 1), False),
    "subm2d": ((60, 60), (3, 3), (1, 1), (1, 1), True),
    "expand2d-5": ((60, 60), (5, 5), (1, 1), (2, 2), False),
    "down2d-k3": ((61, 59), (3, 3), (2, 2), (1, 1), False),
    "down2d-k3-dil2": ((61, 59), (3, 3), (2, 2), (2, 2), False),
    "aniso2d": ((40, 57), (3, 5), (1, 2), (1, 2), False),
}


def pairs(
    coords: torch.Tensor, name: str, builder: str, monkeypatch: pytest.MonkeyPatch
) -> IndicePairs:
    shape, k, s, p, subm = GEOMETRIES[name]
    dil = (2,) * len(k) if "dil2" in name else (1,) * len(k)
    with monkeypatch.context() as m:
        m.setattr(conv, "_use_torch_pairs", lambda c: builder == "torch")
        return get_indice_pairs(
            coords, 2, shape, kernel_size=k, stride=s, padding=p, dilation=dil, subm=subm
        )


def as_sets(ip: IndicePairs) -> list[set[tuple[tuple[int, ...], tuple[int, ...]]]]:
    """Per offset the (input site, output site) pairs by coordinates, not by row."""
    cin, cout = ip.in_coords.tolist(), ip.out_coords.tolist()
    return [
        {(tuple(cin[i]), tuple(cout[o])) for i, o in zip(a.tolist(), b.tolist(), strict=True)}
        for a, b in zip(ip.in_idx, ip.out_idx, strict=True)
    ]


@pytest.mark.parametrize("name", list(GEOMETRIES))
def test_same_pairs_as_spconv(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    shape = GEOMETRIES[name][0]
    x = random_sites(1200 if len(shape) == 3 else 500, shape, 2, seed=4)
    # and every corner of both samples' grid, where the bounds checks bite
    corners = [
        [b, *c]
        for b in (0, 1)
        for c in np.ndindex(*(2,) * len(shape))
        for c in [[(n - 1) * i for n, i in zip(shape, c, strict=True)]]
    ]
    coords = torch.unique(torch.cat([x.coords, torch.tensor(corners, dtype=torch.int32)]), dim=0)
    coords = coords[torch.randperm(len(coords), generator=torch.Generator().manual_seed(0))]
    ref = pairs(coords, name, "spconv", monkeypatch)
    got = pairs(coords, name, "torch", monkeypatch)
    assert got.out_spatial_shape == ref.out_spatial_shape
    assert {tuple(c) for c in got.out_coords.tolist()} == {
        tuple(c) for c in ref.out_coords.tolist()
    }
    assert len(got.out_coords) == len(ref.out_coords)
    assert got.out_coords.dtype == torch.int32
    assert as_sets(got) == as_sets(ref)
    for a in got.out_idx:  # an output row at most once per offset
        assert a.unique().numel() == a.numel()
    if not GEOMETRIES[name][4]:  # regular outputs come sorted by (batch, axes)
        flat = site_keys(got.out_coords, got.out_spatial_shape)
        assert bool((flat[1:] > flat[:-1]).all())


def test_torch_pairs_are_used_for_cuda_coords_when_spconv_has_no_cuda(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from types import SimpleNamespace

    assert conv._spconv_is_cpu_only()  # the PyPI wheel this project pins
    cuda, cpu = SimpleNamespace(is_cuda=True), torch.zeros(1, 4, dtype=torch.int32)
    assert conv._use_torch_pairs(cuda)  # type: ignore[arg-type]
    assert not conv._use_torch_pairs(cpu)
    monkeypatch.setattr(conv, "_spconv_is_cpu_only", lambda: False)  # a CUDA build of spconv
    assert not conv._use_torch_pairs(cuda)  # type: ignore[arg-type]


def test_model_forward_and_gradients_equal_with_either_builder(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The fast network's whole forward (3D U-Net, compression, heads, detection) and its
    gradients on a synthetic cloud: the same with the torch pairs as with spconv's (eval-mode
    BN: in training its batch sums run in row order, which differs for regular convs)."""
    from gevbev_core.data.synth.generate import make_scenario, render_frame
    from gevbev_core.model.gevbev import GevBEV
    from gevbev_core.model.networks import network_config
    from gevbev_core.model.runtime import Perception
    from gevbev_core.model.sparse.voxelize import PointBatch

    cloud = render_frame(make_scenario(3, frames=1, cavs=1, beams=32), 0)[0].points
    torch.manual_seed(0)
    model = GevBEV(network_config("fast")).eval()
    xyz, inten, _ = Perception(model).prepare(cloud)
    points = PointBatch(
        torch.from_numpy(xyz), torch.from_numpy(inten), torch.zeros(len(xyz), dtype=torch.int64), 1
    )
    results = []
    for builder in ("spconv", "torch"):
        monkeypatch.setattr(conv, "_use_torch_pairs", lambda c, b=builder: b == "torch")
        model.zero_grad(set_to_none=True)
        out = model(points)
        total = (
            out.road.evidence.sum() + out.object.sigmas.sum() + out.det.cls.sum()
            + model.backbone.p0(out.backbone, torch.arange(len(out.backbone.point_index))).sum()
        )  # fmt: skip
        total.backward()
        grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
        results.append((out, grads))
    (a, ga), (b, gb) = results
    assert torch.equal(a.backbone.p2.coords, b.backbone.p2.coords)
    assert torch.equal(a.backbone.p4.coords, b.backbone.p4.coords)
    for x, y in (
        (a.backbone.p2.features, b.backbone.p2.features),
        (a.backbone.p4.features, b.backbone.p4.features),
        (a.road.evidence, b.road.evidence),
        (a.object.sigmas, b.object.sigmas),
        (a.det.cls, b.det.cls),
    ):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-5)
    assert ga.keys() == gb.keys() and len(ga) > 50
    for n in ga:  # float32 sums in another row order: relative to each gradient's scale
        scale = float(ga[n].abs().max())
        assert float((ga[n] - gb[n]).abs().max()) <= 1e-5 * max(scale, 1.0), n
