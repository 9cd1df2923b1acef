"""Ego-only and fused BEV maps on the evaluation grid from per-CAV evidence or softmax fields."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gevbev_core.evidential.dirichlet import entropy_uncertainty, probs_uncertainty
from gevbev_core.evidential.field import EvidenceField, draw_in_frame
from gevbev_core.metrics.bev import positive_prediction
from gevbev_core.model.heads.dist_fields import SoftmaxField

__all__ = ["CavDraw", "LayerMap", "draw_cav", "fuse_draws", "layer_map"]

B = NDArray[np.bool_]
F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
Fl = NDArray[np.floating]
Field = EvidenceField | SoftmaxField


@dataclass(frozen=True)
class CavDraw:
    """One CAV's layer field evaluated at M query points of the ego frame.

    values float32[M, 2]: evidence (e_fg, e_bg) of an EvidenceField, or probabilities
    (p_fg, p_bg) of a SoftmaxField (softmax True); observed bool[M]: a centre of the CAV lies
    within nu; has_value bool[M]: the CAV holds a value there (evidence: observed; softmax: the
    query's cell holds a centre of the CAV).
    """

    values: F32
    observed: B
    has_value: B
    softmax: bool


@dataclass(frozen=True)
class LayerMap:
    """One layer on M query points of the ego frame (usually the evaluation grid's cells).

    probs float32[M, 2] (p_fg, p_bg); unc float32[M] in [0, 1]; observed bool[M]; evidence
    float32[M, 2] summed over the contributing CAVs, or None for softmax fields.
    Unobserved points carry p = (0.5, 0.5), u = 1.
    """

    probs: F32
    unc: F32
    observed: B
    evidence: F32 | None

    def __len__(self) -> int:
        return int(self.observed.shape[0])

    @property
    def positive(self) -> B:
        """Bool[M]: p_fg > p_bg at observed points (no guess is made elsewhere)."""
        return positive_prediction(self.probs) & self.observed

    @property
    def confidence(self) -> F32:
        """Float32[M]: p_fg."""
        return np.ascontiguousarray(self.probs[:, 0])

    @property
    def weight(self) -> F64:
        """Float64[M] foreground mass for JIoU: e_fg, or p_fg at observed points (softmax)."""
        if self.evidence is not None:
            return self.evidence[:, 0].astype(np.float64)
        return np.where(self.observed, self.probs[:, 0], 0.0).astype(np.float64)


def _moved(query_xy: Fl, t_field_from_query: F64) -> F64:
    # The same planar move as draw_in_frame (yaw and xy translation), for SoftmaxField.
    t = np.asarray(t_field_from_query, np.float64)
    yaw = np.arctan2(t[1, 0], t[0, 0])
    c, s = np.cos(yaw), np.sin(yaw)
    q = np.asarray(query_xy, np.float64).reshape(-1, 2)
    return np.asarray(q @ np.array([[c, s], [-s, c]]) + t[:2, 3], np.float64)


def _inv(t: F64) -> F64:
    return np.asarray(np.linalg.inv(t), np.float64)


def draw_cav(field: Field, query_xy: Fl, t_cav_from_ego: F64) -> CavDraw:
    """Evaluate one CAV's field at ego-frame points query_xy float[M, 2].

    t_cav_from_ego float64[4, 4] = inv(T_ego_from_cav) (identity for the ego): the queries are
    moved into the CAV's frame and the field is evaluated there (draw_in_frame).
    """
    t = np.asarray(t_cav_from_ego, np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"draw_cav: t_cav_from_ego must be 4x4, got {t.shape}")
    if isinstance(field, SoftmaxField):
        p, _, obs = field.draw_observed(_moved(query_xy, t))
        # SoftmaxField answers (0.5, 0.5) where the query's cell holds no centre. An exact
        # 0.5 from a real centre is treated alike; it would not move a fused average much.
        return CavDraw(p, obs, obs & (p[:, 0] != np.float32(0.5)), True)
    ev, obs = draw_in_frame(field, query_xy, t)
    return CavDraw(ev, obs, obs.copy(), False)


def fuse_draws(draws: Sequence[CavDraw]) -> LayerMap:
    """Fuse the draws of the contributing CAVs (one draw: that CAV's own map).

    Evidence fields: evidence summed over the CAVs, alpha = e + 1, p = alpha / S, u = 2 / S.
    Softmax fields (bev ablation, no evidence to sum): p = mean of the probabilities of the
    CAVs that hold a value at the point (CavDraw.has_value), u = normalised entropy of that p;
    points where no CAV holds a value get p = (0.5, 0.5), u = 1.
    Observed = observed by any CAV (metric nu rule).
    """
    if not draws:
        raise ValueError("fuse_draws: no CAV draws (the ego's own draw is needed at least)")
    m = len(draws[0].observed)
    if any(len(d.observed) != m for d in draws):
        raise ValueError("fuse_draws: the CAV draws cover different numbers of points")
    if len({d.softmax for d in draws}) != 1:
        raise ValueError("fuse_draws: cannot fuse evidence fields with softmax fields")
    observed = np.zeros(m, np.bool_)
    total = np.zeros((m, 2), np.float64)
    n = np.zeros(m, np.float64)
    for d in draws:
        observed |= d.observed
        total += np.where(d.has_value[:, None], d.values, 0.0)
        n += d.has_value
    if not draws[0].softmax:
        ev = total.astype(np.float32)
        p, u = probs_uncertainty(ev)
        return LayerMap(np.asarray(p, np.float32), np.asarray(u, np.float32), observed, ev)
    p = np.full((m, 2), 0.5, np.float64)
    ok = n > 0
    p[ok] = total[ok] / n[ok, None]
    u = np.where(ok, entropy_uncertainty(p), 1.0)
    return LayerMap(p.astype(np.float32), u.astype(np.float32), observed, None)


def layer_map(
    fields: Sequence[Field], query_xy: Fl, t_ego_from_cav: Sequence[F64] | F64
) -> LayerMap:
    """Fused map of fields[k] (CAV k's layer, its sensor frame) at ego-frame points
    query_xy float[M, 2]; t_ego_from_cav[k] float64[4, 4] maps CAV k's frame into the ego's
    (with localization noise when studying it). One field with the identity = ego-only map."""
    tfs = np.asarray(t_ego_from_cav, np.float64).reshape(-1, 4, 4)
    if len(tfs) != len(fields):
        raise ValueError(f"layer_map: {len(fields)} fields but {len(tfs)} transforms")
    return fuse_draws([draw_cav(f, query_xy, _inv(t)) for f, t in zip(fields, tfs, strict=True)])
