"""draw_evidence_torch: values against a slow loop and the numpy field, gradients by gradcheck."""

from __future__ import annotations

import numpy as np
import torch

from gevbev_core.evidential import (
    EvidenceField,
    cell_evidence_torch,
    draw_evidence_torch,
    field_pairs,
)
from tests.gevbev_core.evidential.test_field import random_field, slow_cell_draw, slow_draw


def test_values_match_slow_loop_and_numpy_field():
    rng = np.random.default_rng(10)
    f = random_field(rng, 60)
    q = rng.uniform(-10, 10, (80, 2))
    ref, _ = slow_draw(f.centers, f.evidence, f.sigmas, q, f.nu)
    out = draw_evidence_torch(
        torch.from_numpy(f.centers),
        torch.from_numpy(f.evidence),
        torch.from_numpy(f.sigmas),
        torch.from_numpy(q.astype(np.float32)),
    )
    assert out.dtype == torch.float32 and out.shape == (80, 2)
    np.testing.assert_allclose(out.numpy(), ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out.numpy(), f.draw(q.astype(np.float32)), rtol=1e-5, atol=1e-6)


def test_empty_inputs():
    z = torch.zeros((0, 2))
    out = draw_evidence_torch(z, z, torch.zeros((0, 4)), torch.ones((5, 2)))
    assert out.shape == (5, 2) and (out == 0).all()
    c = torch.zeros((3, 2))
    e = torch.ones((3, 2), requires_grad=True)
    out = draw_evidence_torch(c, e, torch.ones((3, 4)), torch.zeros((0, 2)))
    assert out.shape == (0, 2)
    out.sum().backward()
    assert e.grad is not None and (e.grad == 0).all()


def test_gradcheck_float64():
    rng = np.random.default_rng(11)
    c = torch.from_numpy(rng.uniform(-2, 2, (7, 2)))
    q = torch.from_numpy(rng.uniform(-3, 3, (9, 2)))
    e = torch.from_numpy(rng.uniform(0.5, 3, (7, 2))).requires_grad_()
    s = torch.from_numpy(rng.uniform(0.4, 1.5, (7, 4))).requires_grad_()
    pairs = field_pairs(c, q)
    assert len(pairs[0]) > 10  # the case is not trivially empty
    assert torch.autograd.gradcheck(
        lambda e_, s_: draw_evidence_torch(c, e_, s_, q, pairs=pairs), (e, s), atol=1e-7
    )


def _draw_case(seed: int) -> tuple[torch.Tensor, ...]:
    """Float64 centres [40, 2], queries [50, 2], evidence and sigmas (with gradients) and
    output weights [50, 2] of a random draw."""
    rng = np.random.default_rng(seed)
    c = torch.from_numpy(rng.uniform(-4, 4, (40, 2)))
    q = torch.from_numpy(rng.uniform(-4, 4, (50, 2)))
    e = torch.from_numpy(rng.uniform(0, 3, (40, 2))).requires_grad_()
    s = torch.from_numpy(rng.uniform(0.3, 1.0, (40, 4))).requires_grad_()
    return c, q, e, s, torch.from_numpy(rng.normal(size=(50, 2)))


def test_gradient_matches_plain_autograd_on_the_same_pairs():
    """Chunked custom backward equals autograd through the obvious formula."""
    c, q, e, s, w = _draw_case(12)
    (draw_evidence_torch(c, e, s, q) * w).sum().backward()
    g_e, g_s = e.grad.clone(), s.grad.clone()
    e.grad = s.grad = None
    ia, ib = field_pairs(c, q)
    d = q[ib] - c[ia]
    g = torch.exp(-0.5 * ((d[:, :1] / s[ia][:, 0::2]) ** 2 + (d[:, 1:] / s[ia][:, 1::2]) ** 2))
    out = torch.zeros(50, 2, dtype=torch.float64).index_add(0, ib, e[ia] * g)
    (out * w).sum().backward()
    torch.testing.assert_close(g_e, e.grad)
    torch.testing.assert_close(g_s, s.grad)


def test_cell_evidence_torch_matches_cell_variant():
    rng = np.random.default_rng(13)
    c = rng.uniform(-3, 3, (50, 2)).astype(np.float32)
    e = rng.uniform(0, 4, (50, 2)).astype(np.float32)
    q = rng.uniform(-3, 3, (120, 2)).astype(np.float32)
    q[:10] = c[:10] + 0.01
    et = torch.from_numpy(e).requires_grad_()
    out = cell_evidence_torch(torch.from_numpy(c), et, torch.from_numpy(q), 0.4)
    np.testing.assert_allclose(out.detach().numpy(), slow_cell_draw(c, e, q, 0.4), rtol=1e-6)
    np.testing.assert_allclose(
        out.detach().numpy(), EvidenceField(c, e, None, "ego").draw(q), rtol=1e-6
    )
    out.sum().backward()
    assert et.grad is not None and et.grad.sum() > 0


def test_chunked_pairs_give_the_same_values_and_gradients(monkeypatch):
    """Forward and backward over many chunks of pairs (7 per chunk) equal one chunk."""
    from gevbev_core.evidential import field_torch

    c, q, e, s, w = _draw_case(14)
    runs = []
    for chunk in (10**6, 7):
        monkeypatch.setattr(field_torch, "_CHUNK", chunk)
        e.grad = s.grad = None
        out = draw_evidence_torch(c, e, s, q)
        (out * w).sum().backward()
        runs.append((out.detach(), e.grad.clone(), s.grad.clone()))
    assert len(field_pairs(c, q)[0]) > 50  # several chunks of 7
    for whole, chunked in zip(*runs, strict=True):
        torch.testing.assert_close(chunked, whole)


def test_weights_below_the_exponent_floor_are_zero_with_zero_gradients():
    """exp(-0.5 (d / sx)^2) for d = 1.62 m: sx = 0.1226 gives an exponent of -87.3 (below
    the -87 floor: exactly 0 and no gradient), sx = 0.1231 one of -86.6 (a normal float
    ~2e-38 with gradients)."""
    c = torch.zeros((1, 2))
    q = torch.tensor([[1.62, 0.0]])
    for sx, zero in ((0.1226, True), (0.1231, False)):
        e = torch.ones((1, 2), requires_grad=True)
        s = torch.tensor([[sx, 1.0, sx, 1.0]], requires_grad=True)
        out = draw_evidence_torch(c, e, s, q)
        out.sum().backward()
        assert e.grad is not None and s.grad is not None
        if zero:
            assert (out == 0).all() and (e.grad == 0).all() and (s.grad == 0).all()
        else:
            assert (out > 1e-38).all() and (e.grad > 0).all() and (s.grad[0, 0::2] > 0).all()
