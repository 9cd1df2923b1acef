"""Fusion on the grid against per-cell loops over CAVs: evidence sums, softmax means, masks."""

from __future__ import annotations

import numpy as np
import pytest

from gevbev_core.data.types import GridSpec
from gevbev_core.eval.fuse import draw_cav, fuse_draws, layer_map
from gevbev_core.evidential import EvidenceField
from gevbev_core.model.heads.dist_fields import SoftmaxField

NU = 2.0


def _pose(x: float, y: float, yaw_deg: float, z: float = 0.0) -> np.ndarray:
    a = np.deg2rad(yaw_deg)
    t = np.eye(4)
    t[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    t[:3, 3] = (x, y, z)
    return t


#: T_ego_from_cav of three CAVs: the ego and two rotated, shifted cooperators.
POSES = (np.eye(4), _pose(6.0, -3.0, 37.0, 0.3), _pose(-5.0, 4.0, -118.0))
GRID = GridSpec(0.4, 40, 34, -8.0, -6.8)


def _in_cav(t_ego_from_cav: np.ndarray, x: float, y: float) -> np.ndarray:
    """A ground point of the ego frame in the CAV's frame (full 4x4 inverse)."""
    return (np.linalg.inv(t_ego_from_cav) @ np.array([x, y, 0.0, 1.0]))[:2]


def _evidence_fields(rng: np.random.Generator) -> list[EvidenceField]:
    out = []
    for k in range(3):
        n = 40 + 10 * k
        c = rng.uniform(-4, 4, (n, 2))
        e = rng.uniform(0, 3, (n, 2)) * (rng.random((n, 1)) < 0.8)
        s = rng.uniform(0.2, 1.2, (n, 4))
        out.append(EvidenceField(c, e, s, f"cav{k}", NU))
    return out


def _softmax_fields(rng: np.random.Generator) -> list[SoftmaxField]:
    out = []
    for k in range(3):
        cells = rng.choice(30 * 30, 500, replace=False)  # at most one centre per 0.4 m cell
        c = (np.c_[cells % 30, cells // 30] - 15 + 0.5) * 0.4 + rng.uniform(-0.19, 0.19, (500, 2))
        p_fg = rng.random(500)
        out.append(SoftmaxField(c, np.c_[p_fg, 1 - p_fg], f"cav{k}", NU))
    return out


def test_fused_evidence_is_the_per_cell_sum_of_each_cavs_draw():
    fields = _evidence_fields(np.random.default_rng(0))
    cells = GRID.cell_centers()
    got = layer_map(fields, cells, np.stack(POSES))
    assert got.evidence is not None
    want_e = np.zeros((len(cells), 2))
    want_obs = np.zeros(len(cells), bool)
    for n, (x, y) in enumerate(cells):
        for f, t in zip(fields, POSES, strict=True):
            q = _in_cav(t, x, y)
            want_e[n] += f.draw(q[None])[0]
            want_obs[n] |= bool((np.hypot(*(f.centers - q).T) < NU).any())
    np.testing.assert_allclose(got.evidence, want_e, rtol=2e-5, atol=1e-6)
    np.testing.assert_array_equal(got.observed, want_obs)
    s = want_e.sum(1) + 2
    np.testing.assert_allclose(got.probs, (want_e + 1) / s[:, None], rtol=2e-5)
    np.testing.assert_allclose(got.unc, 2 / s, rtol=2e-5)
    assert 0.2 < want_obs.mean() < 1.0  # some cells unobserved: the mask is exercised
    # Unobserved: no evidence, u = 1, never positive.
    assert (got.unc[~want_obs] == 1).all() and not got.positive[~want_obs].any()
    np.testing.assert_array_equal(got.positive, (got.probs[:, 0] > got.probs[:, 1]) & want_obs)


def test_ego_only_is_the_egos_own_draw():
    fields = _evidence_fields(np.random.default_rng(1))
    cells = GRID.cell_centers()
    ego = layer_map(fields[:1], cells, np.eye(4)[None])
    ev, obs = fields[0].draw_observed(cells)
    assert ego.evidence is not None
    np.testing.assert_array_equal(ego.evidence, ev)
    np.testing.assert_array_equal(ego.observed, obs)
    fused = layer_map(fields, cells, np.stack(POSES))
    assert (fused.observed >= ego.observed).all() and fused.observed.sum() > ego.observed.sum()


def test_softmax_fusion_averages_the_cavs_holding_a_value():
    fields = _softmax_fields(np.random.default_rng(2))
    cells = GRID.cell_centers()
    got = layer_map(fields, cells, np.stack(POSES))
    assert got.evidence is None
    want_p = np.full((len(cells), 2), 0.5)
    want_obs = np.zeros(len(cells), bool)
    holders = np.zeros(len(cells), int)
    for n, (x, y) in enumerate(cells):
        ps = []
        for f, t in zip(fields, POSES, strict=True):
            q = _in_cav(t, x, y)
            want_obs[n] |= bool((np.hypot(*(f.centers - q).T) < NU).any())
            same = (np.floor(f.centers / 0.4) == np.floor(q / 0.4)).all(axis=1)
            if same.any():
                ps.append(f.probs[np.flatnonzero(same)[0]])
        if ps:
            want_p[n] = np.mean(ps, axis=0)
            holders[n] = len(ps)
    want_u = -(want_p * np.log(want_p)).sum(1) / np.log(2)
    np.testing.assert_allclose(got.probs, want_p, atol=1e-6)
    np.testing.assert_allclose(got.unc, want_u, atol=1e-5)
    np.testing.assert_array_equal(got.observed, want_obs)
    assert (holders >= 2).sum() > 3  # averaging really happens somewhere
    # JIoU weight: p_fg where observed, 0 elsewhere.
    np.testing.assert_allclose(got.weight, np.where(want_obs, want_p[:, 0], 0), atol=1e-6)


def test_draw_cav_checks_and_empty_fields():
    cells = GRID.cell_centers()
    with pytest.raises(ValueError, match="4x4"):
        draw_cav(EvidenceField.empty("e"), cells, np.eye(3))
    with pytest.raises(ValueError, match="no CAV"):
        fuse_draws([])
    d_e = draw_cav(EvidenceField.empty("e"), cells, np.eye(4))
    d_s = draw_cav(SoftmaxField.empty("s"), cells, np.eye(4))
    with pytest.raises(ValueError, match="softmax"):
        fuse_draws([d_e, d_s])
    m = fuse_draws([d_e, d_e])
    assert not m.observed.any() and (m.unc == 1).all() and not m.positive.any()
    none = fuse_draws([draw_cav(EvidenceField.empty("e"), np.zeros((0, 2)), np.eye(4))])
    assert none.probs.shape == (0, 2) and none.unc.shape == (0,)
    with pytest.raises(ValueError, match="transforms"):
        layer_map([EvidenceField.empty("e")], cells, np.stack(POSES))
