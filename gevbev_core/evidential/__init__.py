"""Evidential BEV maps: evidence fields, Dirichlet probabilities and uncertainty, EDL losses."""

from gevbev_core.evidential.dirichlet import (
    entropy_uncertainty,
    entropy_uncertainty_torch,
    probs_uncertainty,
    probs_uncertainty_torch,
)
from gevbev_core.evidential.field import (
    EvidenceField,
    draw_in_frame,
    draw_observed_shared,
    rasterize_shared,
)
from gevbev_core.evidential.field_torch import (
    cell_evidence_torch,
    draw_evidence_torch,
    field_pairs,
)
from gevbev_core.evidential.loss import cross_entropy_loss, edl_mse_loss, kl_dirichlet_uniform
from gevbev_core.evidential.neighbours import neighbour_pairs

__all__ = [
    "EvidenceField",
    "cell_evidence_torch",
    "cross_entropy_loss",
    "draw_evidence_torch",
    "draw_in_frame",
    "draw_observed_shared",
    "edl_mse_loss",
    "entropy_uncertainty",
    "entropy_uncertainty_torch",
    "field_pairs",
    "kl_dirichlet_uniform",
    "neighbour_pairs",
    "probs_uncertainty",
    "probs_uncertainty_torch",
    "rasterize_shared",
]
