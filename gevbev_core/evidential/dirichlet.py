"""Dirichlet probabilities and uncertainty from evidence (Sensoy 2018), numpy and torch."""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

__all__ = [
    "entropy_uncertainty",
    "entropy_uncertainty_torch",
    "probs_uncertainty",
    "probs_uncertainty_torch",
]

Fl = NDArray[np.floating]


def probs_uncertainty(evidence: Fl) -> tuple[Fl, Fl]:
    """Expected probabilities p [..., K] and uncertainty u [...] of evidence e [..., K] >= 0.

    alpha = e + 1, S = sum_k alpha_k, p = alpha / S, u = K / S (in (0, 1]; 1 = no evidence).
    Float32 in gives float32 out.
    """
    e = np.asarray(evidence)
    dt = e.dtype if np.issubdtype(e.dtype, np.floating) else np.float64
    alpha = e.astype(dt) + 1
    s = alpha.sum(axis=-1, keepdims=True)
    return alpha / s, (e.shape[-1] / s)[..., 0]


def probs_uncertainty_torch(evidence: Tensor) -> tuple[Tensor, Tensor]:
    """Torch twin of probs_uncertainty: p [..., K], u [...] (differentiable)."""
    alpha = evidence + 1
    s = alpha.sum(dim=-1, keepdim=True)
    return alpha / s, (evidence.shape[-1] / s).squeeze(-1)


def entropy_uncertainty(probs: Fl) -> Fl:
    """Normalised entropy u = -sum_k p_k log p_k / log K in [0, 1] of probabilities [..., K].

    The uncertainty of the softmax `bev` ablation (0 log 0 = 0).
    """
    p = np.asarray(probs)
    dt = p.dtype if np.issubdtype(p.dtype, np.floating) else np.float64
    p = p.astype(dt)
    plogp = np.where(p > 0, p * np.log(np.where(p > 0, p, 1)), 0)
    return np.asarray(-plogp.sum(axis=-1) / np.log(p.shape[-1]), dt)


def entropy_uncertainty_torch(probs: Tensor) -> Tensor:
    """Torch twin of entropy_uncertainty."""
    plogp = torch.special.xlogy(probs, probs)
    u: Tensor = -plogp.sum(dim=-1) / float(np.log(probs.shape[-1]))
    return u
