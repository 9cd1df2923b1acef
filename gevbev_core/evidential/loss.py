"""EDL loss (Sensoy 2018, MSE form with annealed KL) and the softmax cross-entropy variant."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "annealing_coefficient",
    "cross_entropy_loss",
    "edl_mse_loss",
    "edl_mse_terms",
    "kl_dirichlet_uniform",
    "onehot_fg_bg",
]

#: A_max of method.md section 4: the KL weight reaches 1 after this many epochs.
ANNEALING_EPOCHS = 50.0


def annealing_coefficient(epoch: float, annealing_epochs: float = ANNEALING_EPOCHS) -> float:
    """lambda_t = min(1, epoch / A_max)."""
    if annealing_epochs <= 0:
        raise ValueError(f"annealing_epochs must be > 0, got {annealing_epochs}")
    return min(1.0, max(0.0, epoch / annealing_epochs))


def kl_dirichlet_uniform(alpha: Tensor) -> Tensor:
    """KL(Dir(alpha) || Dir(1, ..., 1)) per row: float[M] of alpha float[M, K] > 0.

    = lgamma(S) - sum_k lgamma(alpha_k) - lgamma(K)
      + sum_k (alpha_k - 1) (digamma(alpha_k) - digamma(S)), S = sum_k alpha_k.
    """
    k = alpha.shape[-1]
    s = alpha.sum(dim=-1, keepdim=True)
    first = torch.lgamma(s).squeeze(-1) - torch.lgamma(alpha).sum(-1)
    first = first - torch.lgamma(alpha.new_tensor(float(k)))
    second = ((alpha - 1) * (torch.digamma(alpha) - torch.digamma(s))).sum(-1)
    return first + second


def onehot_fg_bg(fg_labels: Tensor, dtype: torch.dtype) -> Tensor:
    """One-hot y [M, 2] in the evidence column order (fg, bg) of labels 1 = fg, 0 = bg."""
    fg = (fg_labels == 1).to(dtype)
    return torch.stack([fg, 1 - fg], dim=-1)


def edl_mse_terms(evidence: Tensor, y: Tensor, lam: float) -> Tensor:
    """Per-sample EDL MSE loss float[M] of evidence [M, K] >= 0 and one-hot targets y [M, K].

    sum_k (y_k - p_k)^2 + p_k (1 - p_k) / (S + 1) + lam * KL(Dir(alpha~) || Dir(1)) with
    alpha = e + 1, p = alpha / S and alpha~ = y + (1 - y) * alpha (the evidence of the true
    class removed, so that the KL term only penalises misleading evidence).
    """
    alpha = evidence + 1
    s = alpha.sum(dim=-1, keepdim=True)
    p = alpha / s
    err = ((y - p) ** 2).sum(-1)
    var = (p * (1 - p) / (s + 1)).sum(-1)
    alpha_t = y + (1 - y) * alpha
    return err + var + lam * kl_dirichlet_uniform(alpha_t)


def edl_mse_loss(
    evidence: Tensor,
    fg_labels: Tensor,
    *,
    epoch: float,
    annealing_epochs: float = ANNEALING_EPOCHS,
) -> Tensor:
    """Mean EDL MSE loss over the valid samples (scalar).

    evidence: float[M, 2] = (e_fg, e_bg) >= 0 drawn at the target points; fg_labels: int[M],
    1 = foreground, 0 = background, < 0 ignored. Reduction: mean over the valid samples (0,
    still attached to the graph, when there are none), as the reference's `.mean()`.
    """
    valid = fg_labels >= 0
    if not bool(valid.any()):
        return evidence.sum() * 0.0
    e = evidence[valid]
    y = onehot_fg_bg(fg_labels[valid], e.dtype)
    lam = annealing_coefficient(epoch, annealing_epochs)
    return edl_mse_terms(e, y, lam).mean()


def cross_entropy_loss(logits: Tensor, fg_labels: Tensor) -> Tensor:
    """Softmax cross-entropy of logits float[M, 2] (fg, bg) for the `bev` ablation (scalar).

    fg_labels as in edl_mse_loss; mean over the valid samples (0 when there are none).
    """
    valid = fg_labels >= 0
    if not bool(valid.any()):
        return logits.sum() * 0.0
    target = (fg_labels[valid] != 1).long()  # column 0 = fg, 1 = bg
    return F.cross_entropy(logits[valid], target)
