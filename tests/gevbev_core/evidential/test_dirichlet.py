"""Dirichlet probabilities / uncertainty and normalised entropy, numpy and torch."""

from __future__ import annotations

import math

import numpy as np
import torch

from gevbev_core.evidential import (
    entropy_uncertainty,
    entropy_uncertainty_torch,
    probs_uncertainty,
    probs_uncertainty_torch,
)


def test_probs_uncertainty_hand_values():
    e = np.array([[0.0, 0.0], [2.0, 0.0], [8.0, 8.0]], np.float32)
    p, u = probs_uncertainty(e)
    assert p.dtype == np.float32 and u.shape == (3,)
    np.testing.assert_allclose(p, [[0.5, 0.5], [0.75, 0.25], [0.5, 0.5]])
    np.testing.assert_allclose(u, [1.0, 0.5, 1 / 9], rtol=1e-6)
    pt, ut = probs_uncertainty_torch(torch.from_numpy(e))
    np.testing.assert_allclose(pt.numpy(), p)
    np.testing.assert_allclose(ut.numpy(), u)


def test_probs_uncertainty_batched_shape():
    e = np.random.default_rng(0).uniform(0, 5, (4, 6, 3))
    p, u = probs_uncertainty(e)
    assert p.shape == (4, 6, 3) and u.shape == (4, 6)
    np.testing.assert_allclose(p.sum(-1), 1.0)
    np.testing.assert_allclose(u, 3 / (e + 1).sum(-1))


def test_entropy_uncertainty():
    p = np.array([[0.5, 0.5], [1.0, 0.0], [0.9, 0.1]])
    u = entropy_uncertainty(p)
    h = -(0.9 * math.log(0.9) + 0.1 * math.log(0.1)) / math.log(2)
    np.testing.assert_allclose(u, [1.0, 0.0, h])
    np.testing.assert_allclose(entropy_uncertainty_torch(torch.from_numpy(p)).numpy(), u)
