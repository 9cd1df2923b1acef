"""EDL MSE loss with annealed KL and the cross-entropy variant, against independent formulas."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.distributions import Dirichlet, kl_divergence

from gevbev_core.evidential import cross_entropy_loss, edl_mse_loss, kl_dirichlet_uniform
from gevbev_core.evidential.loss import annealing_coefficient


def kl_closed_form(alpha):
    """KL(Dir(alpha) || Dir(1)) per row from math.lgamma / a digamma series, loops only."""

    def digamma(x):
        r = 0.0
        while x < 12:  # recurrence psi(x) = psi(x + 1) - 1 / x, then the asymptotic series
            r -= 1 / x
            x += 1
        f = 1 / (x * x)
        series = f * (1 / 12 - f * (1 / 120 - f * (1 / 252 - f * (1 / 240 - f / 132))))
        return r + math.log(x) - 0.5 / x - series

    out = []
    for a in alpha:
        s = sum(a)
        v = math.lgamma(s) - sum(math.lgamma(x) for x in a) - math.lgamma(len(a))
        v += sum((x - 1) * (digamma(x) - digamma(s)) for x in a)
        out.append(v)
    return np.array(out)


def slow_edl(evidence, labels, lam):
    total, n = 0.0, 0
    for e, lbl in zip(evidence, labels, strict=True):
        if lbl < 0:
            continue
        y = [1.0, 0.0] if lbl == 1 else [0.0, 1.0]
        a = [x + 1 for x in e]
        s = sum(a)
        p = [x / s for x in a]
        v = sum((y[k] - p[k]) ** 2 + p[k] * (1 - p[k]) / (s + 1) for k in range(2))
        at = [(a[k] - 1) * (1 - y[k]) + 1 for k in range(2)]
        v += lam * kl_closed_form([at])[0]
        total += v
        n += 1
    return total / n


def test_kl_against_closed_form_and_torch_distributions():
    rng = np.random.default_rng(0)
    alpha = rng.uniform(0.2, 20, (50, 2))
    alpha[0] = 1.0  # KL of the uniform to itself is 0
    got = kl_dirichlet_uniform(torch.from_numpy(alpha)).numpy()
    np.testing.assert_allclose(got, kl_closed_form(alpha), rtol=1e-9, atol=1e-10)
    a = torch.from_numpy(alpha)
    ref = kl_divergence(Dirichlet(a), Dirichlet(torch.ones_like(a))).numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-10)
    assert abs(got[0]) < 1e-12
    alpha3 = torch.from_numpy(rng.uniform(0.5, 9, (10, 3)))
    ref3 = kl_divergence(Dirichlet(alpha3), Dirichlet(torch.ones_like(alpha3)))
    torch.testing.assert_close(kl_dirichlet_uniform(alpha3), ref3)


@pytest.mark.parametrize("epoch", [0, 10, 50, 80])
def test_edl_loss_against_loop(epoch):
    rng = np.random.default_rng(1)
    e = rng.uniform(0, 10, (40, 2))
    labels = rng.integers(-1, 2, 40)
    lam = min(1.0, epoch / 50)
    got = edl_mse_loss(torch.from_numpy(e), torch.from_numpy(labels), epoch=epoch)
    assert got.shape == ()
    assert got.item() == pytest.approx(slow_edl(e, labels, lam), rel=1e-9)


def test_edl_loss_hand_case_and_ignored_labels():
    # No evidence, fg label: p = (0.5, 0.5), S = 2 -> 0.25 + 0.25 + 2 * 0.25 / 3; KL(Dir(1)) = 0.
    e = torch.tensor([[0.0, 0.0], [5.0, 1.0]])
    got = edl_mse_loss(e, torch.tensor([1, -1]), epoch=100)
    assert got.item() == pytest.approx(0.5 + 0.5 / 3, rel=1e-6)
    # Evidence only for the true class leaves alpha~ = 1: the KL term vanishes.
    e = torch.tensor([[9.0, 0.0]])
    a = edl_mse_loss(e, torch.tensor([1]), epoch=0).item()
    b = edl_mse_loss(e, torch.tensor([1]), epoch=100).item()
    assert a == pytest.approx(b)
    # Misleading evidence is punished more as the KL weight anneals in.
    e = torch.tensor([[0.0, 9.0]])
    assert (
        edl_mse_loss(e, torch.tensor([1]), epoch=50).item()
        > edl_mse_loss(e, torch.tensor([1]), epoch=0).item()
    )


def test_all_ignored_gives_zero_with_graph():
    e = torch.ones((3, 2), requires_grad=True)
    loss = edl_mse_loss(e, torch.tensor([-1, -1, -1]), epoch=3)
    assert loss.item() == 0.0
    loss.backward()
    assert e.grad is not None and (e.grad == 0).all()
    assert cross_entropy_loss(e, torch.tensor([-1, -1, -1])).item() == 0.0


def test_edl_gradient_reduces_loss():
    e = torch.tensor([[1.0, 2.0], [3.0, 0.5]], requires_grad=True)
    labels = torch.tensor([1, 0])
    loss = edl_mse_loss(e, labels, epoch=60)
    loss.backward()
    with torch.no_grad():
        e2 = (e - 0.1 * e.grad).clamp(min=0)
    assert edl_mse_loss(e2, labels, epoch=60) < loss


def test_cross_entropy_and_annealing():
    logits = torch.tensor([[2.0, 0.0], [0.0, 1.0], [5.0, 5.0]])
    got = cross_entropy_loss(logits, torch.tensor([1, 0, -1])).item()
    ref = (math.log(1 + math.exp(-2.0)) + math.log(1 + math.exp(-1.0))) / 2
    assert got == pytest.approx(ref, rel=1e-6)
    assert annealing_coefficient(0) == 0.0
    assert annealing_coefficient(25) == 0.5
    assert annealing_coefficient(500) == 1.0
    with pytest.raises(ValueError, match="annealing_epochs"):
        annealing_coefficient(1, 0)
