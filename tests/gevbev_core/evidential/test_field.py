"""EvidenceField.draw / observed / rasterize against slow double-loop references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gevbev_core.data.types import GridSpec
from gevbev_core.evidential import EvidenceField, draw_in_frame
from gevbev_core.evidential.field import BOUNDARY_TOL
from gevbev_core.evidential.neighbours import (
    CentreTable,
    PackedRows,
    _flat_blocks,
    _sweep,
    neighbour_pairs,
    pair_blocks,
)


def slow_draw(centers, evidence, sigmas, queries, nu):
    """Obviously-correct double loop: (evidence [M, 2], observed [M])."""
    out = np.zeros((len(queries), 2))
    obs = np.zeros(len(queries), bool)
    for j, (qx, qy) in enumerate(queries.astype(np.float64)):
        for i, (cx, cy) in enumerate(centers.astype(np.float64)):
            dx, dy = qx - cx, qy - cy
            if math.hypot(dx, dy) >= nu * (1 - BOUNDARY_TOL):
                continue
            obs[j] = True
            for k in range(2):
                sx, sy = float(sigmas[i, 2 * k]), float(sigmas[i, 2 * k + 1])
                out[j, k] += evidence[i, k] * math.exp(-0.5 * ((dx / sx) ** 2 + (dy / sy) ** 2))
    return out, obs


def slow_cell_draw(centers, evidence, queries, cell):
    out = np.zeros((len(queries), 2))
    for j, q in enumerate(queries.astype(np.float64)):
        for i, c in enumerate(centers.astype(np.float64)):
            if (math.floor(q[0] / cell), math.floor(q[1] / cell)) == (
                math.floor(c[0] / cell),
                math.floor(c[1] / cell),
            ):
                out[j] += evidence[i]
    return out


def random_field(rng, n, extent=8.0, on_grid=False):
    if on_grid:
        cells = rng.choice(int(2 * extent / 0.4) ** 2, n, replace=False)
        w = int(2 * extent / 0.4)
        c = np.stack([cells % w, cells // w], 1) * 0.4 - extent + 0.2
    else:
        c = rng.uniform(-extent, extent, (n, 2))
    e = rng.uniform(0, 5, (n, 2)) * (rng.random((n, 1)) > 0.1)
    s = rng.uniform(0.2, 1.2, (n, 4))
    return EvidenceField(c, e, s, "ego")


@pytest.mark.parametrize("on_grid", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_draw_matches_double_loop(seed, on_grid):
    rng = np.random.default_rng(seed)
    f = random_field(rng, 70, on_grid=on_grid)
    q = rng.uniform(-10, 10, (90, 2))
    if on_grid:  # cell centres of a 0.4 m grid: many pairs at exactly nu
        q = GridSpec.centered(8.0, 0.4).cell_centers()[rng.choice(1600, 90, replace=False)]
    ref, ref_obs = slow_draw(f.centers, f.evidence, f.sigmas, q, f.nu)
    ev, obs = f.draw_observed(q)
    assert ev.dtype == np.float32 and ev.shape == (90, 2)
    np.testing.assert_allclose(ev, ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(obs, ref_obs)
    np.testing.assert_array_equal(f.observed(q), ref_obs)
    np.testing.assert_array_equal(f.draw(q), ev)


def test_dense_grid_many_pairs_matches_vectorised_reference():
    """A 250 x 250-like case in miniature: every strategy of the sweep is exercised."""
    rng = np.random.default_rng(5)
    grid = GridSpec.centered(12.0, 0.4)
    q = grid.cell_centers()
    f = random_field(rng, 1500, extent=12.0, on_grid=True)
    d = q[:, None, :] - f.centers.astype(np.float64)[None]
    hit = np.hypot(d[..., 0], d[..., 1]) < f.nu * (1 - BOUNDARY_TOL)
    s = f.sigmas.astype(np.float64)
    ref = np.stack(
        [
            (
                f.evidence[None, :, k]
                * np.exp(
                    -0.5 * ((d[..., 0] / s[:, 2 * k]) ** 2 + (d[..., 1] / s[:, 2 * k + 1]) ** 2)
                )
                * hit
            ).sum(1)
            for k in (0, 1)
        ],
        1,
    )
    ev, obs = f.draw_observed(q)
    np.testing.assert_allclose(ev, ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(obs, hit.any(1))
    # Grid rule: cells whose integer offset to a centre's cell has di^2 + dj^2 < 25.
    ci, _ = grid.cell_of(f.centers.astype(np.float64))
    r, c = np.divmod(np.arange(grid.num_cells), grid.width)
    rc, cc = np.divmod(ci, grid.width)
    int_rule = (((r[:, None] - rc[None]) ** 2 + (c[:, None] - cc[None]) ** 2) < 25).any(1)
    np.testing.assert_array_equal(obs, int_rule)


def brute_pairs(a, b, r):
    d = np.hypot(*(b[None] - a[:, None]).transpose(2, 0, 1))
    return set(zip(*map(np.ndarray.tolist, np.nonzero(d < r)), strict=True))


@pytest.mark.parametrize(
    "strategy",
    [
        lambda a, b, r: _sweep(a, b, r, r / 5, rows_are_b=False),
        lambda a, b, r: _sweep(b, a, r, r / 5, rows_are_b=True),
        lambda a, b, r: _sweep(a, b, r, r / 2, rows_are_b=False),
        _flat_blocks,
        pair_blocks,
    ],
)
def test_every_neighbour_strategy_finds_exactly_the_pairs(strategy):
    rng = np.random.default_rng(3)
    # Clustered, duplicated and spread points: several per cell on both sides.
    a = np.concatenate(
        [rng.normal(0, 1.5, (300, 2)), np.full((5, 2), 0.33), rng.uniform(-9, 9, (50, 2))]
    )
    b = np.concatenate([rng.normal(0.5, 2.0, (250, 2)), np.full((4, 2), 0.33)])
    got = []
    for blk in strategy(a, b, 2.0):
        sel = np.flatnonzero(blk.hit)
        if blk.b_unique:
            real = blk.ib[blk.ib < len(b)]
            assert len(np.unique(real)) == len(real)
        assert (blk.ia[sel] < len(a)).all() and (blk.ib[sel] < len(b)).all()
        got += list(zip(blk.ia[sel].tolist(), blk.ib[sel].tolist(), strict=True))
    assert len(got) == len(set(got))
    assert set(got) == brute_pairs(a, b, 2.0)


def test_neighbour_pairs_empty_and_far():
    z = np.zeros((0, 2))
    assert all(len(x) == 0 for x in neighbour_pairs(z, np.ones((3, 2)), 2.0))
    assert all(len(x) == 0 for x in neighbour_pairs(np.ones((3, 2)), z, 2.0))
    ia, _ = neighbour_pairs(np.zeros((3, 2)), np.full((2, 2), 1e5), 2.0)
    assert len(ia) == 0


def test_empty_field_empty_queries_and_far_queries():
    f = random_field(np.random.default_rng(0), 20)
    ev, obs = f.draw_observed(np.zeros((0, 2)))
    assert ev.shape == (0, 2) and obs.shape == (0,)
    empty = EvidenceField.empty("ego")
    ev, obs = empty.draw_observed(np.zeros((4, 2)))
    assert (ev == 0).all() and not obs.any() and ev.shape == (4, 2)
    far = np.array([[500.0, 0.0], [-30.0, 40.0], [1e6, -1e6]])
    ev, obs = f.draw_observed(far)
    assert (ev == 0).all() and not obs.any()


def test_exactly_at_nu_is_outside():
    f = EvidenceField(
        np.array([[0.0, 0.0]]), np.array([[3.0, 1.0]]), np.full((1, 4), 0.5), "ego", nu=2.0
    )
    q = np.array([[2.0, 0.0], [0.0, -2.0], [1.2, 1.6], [1.9999, 0.0], [2.0001, 0.0], [0, 0]])
    ev, obs = f.draw_observed(q)
    np.testing.assert_array_equal(obs, [False, False, False, True, False, True])
    assert (ev[:3] == 0).all() and (ev[4] == 0).all()
    np.testing.assert_allclose(ev[5], [3.0, 1.0])
    np.testing.assert_allclose(ev[3, 0], 3.0 * math.exp(-0.5 * (1.9999 / 0.5) ** 2), rtol=1e-5)


def test_cell_variant_sums_centres_of_the_query_cell():
    rng = np.random.default_rng(4)
    c = np.concatenate([rng.uniform(-3, 3, (40, 2)), [[0.1, 0.1], [0.3, 0.05], [-0.1, 0.1]]])
    e = rng.uniform(0, 4, (len(c), 2))
    f = EvidenceField(c, e, None, "ego", cell_size=0.4)
    q = np.concatenate([rng.uniform(-4, 4, (200, 2)), [[0.2, 0.2], [-0.05, 0.39]]])
    ev, obs = f.draw_observed(q)
    np.testing.assert_allclose(ev, slow_cell_draw(f.centers, f.evidence, q, 0.4), rtol=1e-6)
    np.testing.assert_allclose(ev[-2], f.evidence[-3] + f.evidence[-2], rtol=1e-6)
    ones = np.ones_like(f.evidence)
    ref_obs = slow_draw(f.centers, ones, np.ones((len(c), 4)), q, f.nu)[1]
    np.testing.assert_array_equal(obs, ref_obs)


def test_rasterize_returns_observed_cells_in_order():
    rng = np.random.default_rng(6)
    f = random_field(rng, 30, extent=4.0)
    grid = GridSpec(0.4, 30, 25, -6.0, -5.0)
    idx, ev = f.rasterize(grid)
    ref, ref_obs = slow_draw(f.centers, f.evidence, f.sigmas, grid.cell_centers(), f.nu)
    assert idx.dtype == np.uint32 and ev.dtype == np.float32
    np.testing.assert_array_equal(idx, np.flatnonzero(ref_obs))
    np.testing.assert_allclose(ev, ref[ref_obs], rtol=1e-5, atol=1e-6)


def test_draw_in_frame_equals_drawing_transformed_points():
    rng = np.random.default_rng(7)
    f = random_field(rng, 50)
    yaw, t = 0.7, np.array([3.0, -2.0])
    tf = np.eye(4)
    tf[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    tf[:2, 3] = t
    tf[2, 3] = 1.5  # height offset between the frames does not matter in BEV
    q_other = rng.uniform(-8, 8, (60, 2))
    q_field = np.array([tf[:2, :2] @ p + t for p in q_other])
    ev, obs = draw_in_frame(f, q_other, tf)
    ref, ref_obs = slow_draw(f.centers, f.evidence, f.sigmas, q_field, f.nu)
    np.testing.assert_allclose(ev, ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(obs, ref_obs)


def test_validation_names_the_field():
    with pytest.raises(ValueError, match="evidence"):
        EvidenceField(np.zeros((2, 2)), -np.ones((2, 2)), None, "ego")
    with pytest.raises(ValueError, match="sigmas"):
        EvidenceField(np.zeros((2, 2)), np.ones((2, 2)), np.zeros((2, 4)), "ego")
    with pytest.raises(ValueError, match="centers"):
        EvidenceField(np.zeros((2, 3)), np.ones((2, 2)), None, "ego")


def test_centre_table_finds_exactly_the_pairs_with_their_offsets():
    rng = np.random.default_rng(8)
    a = np.concatenate(
        [rng.normal(0, 1.5, (300, 2)), np.full((5, 2), 0.33), rng.uniform(-9, 9, (50, 2))]
    )
    b = np.concatenate([rng.normal(0.5, 2.0, (250, 2)), np.full((4, 2), 0.33), [[50.0, 50.0]]])
    table = CentreTable.build(a + 40.0, 2.0)
    assert table is not None and len(table) == len(a)
    assert sorted(table.order.tolist()) == list(range(len(a)))
    got = set()
    seen_queries: list[int] = []
    for qp in table.pairs(b + 40.0):
        seen_queries += qp.query.tolist()
        owner = np.repeat(qp.query, np.diff(np.append(qp.start, len(qp.dx))))
        centre = table.order[qp.centre]
        d = a[centre] - b[owner]  # offsets centre - query, far from the origin (+40 m)
        np.testing.assert_allclose(qp.dx, d[:, 0], atol=1e-6)
        np.testing.assert_allclose(qp.dy, d[:, 1], atol=1e-6)
        sel = np.flatnonzero(qp.hit)
        got |= set(zip(centre[sel].tolist(), owner[sel].tolist(), strict=True))
    assert seen_queries == sorted(set(seen_queries))  # increasing, each query in one chunk
    assert len(b) - 1 not in seen_queries  # the far query has no candidate at all
    assert got == brute_pairs(a, b, 2.0)


def test_packed_rows_take_whole_rows():
    rows = np.arange(30, dtype=np.float32).reshape(5, 6)
    packed = PackedRows(rows)
    got = packed.take(np.array([4, 0, 0, 2]))
    assert len(packed) == 5 and got.dtype == np.float32 and got.shape == (4, 8)
    np.testing.assert_array_equal(got[:, :6], rows[[4, 0, 0, 2]])
    assert (got[:, 6:] == 0).all()
    assert PackedRows(np.zeros((0, 3))).take(np.zeros(0, np.intp)).shape == (0, 4)


def test_centre_table_empty_and_too_spread():
    empty = CentreTable.build(np.zeros((0, 2)), 2.0)
    assert empty is not None and list(empty.pairs(np.ones((3, 2)))) == []
    assert CentreTable.build(np.array([[0.0, 0.0], [1e4, 1e4]]), 2.0) is None


def test_spread_field_falls_back_to_blocks_and_matches_the_double_loop():
    """Centres kilometres apart: no dense table, the block sweep answers the same way."""
    rng = np.random.default_rng(9)
    f0 = random_field(rng, 40)
    far = np.concatenate([f0.centers, f0.centers + 5000.0])
    f = EvidenceField(far, np.tile(f0.evidence, (2, 1)), np.tile(f0.sigmas, (2, 1)), "ego")
    q = np.concatenate([rng.uniform(-10, 10, (40, 2)), rng.uniform(4990, 5010, (40, 2))])
    ref, ref_obs = slow_draw(f.centers, f.evidence, f.sigmas, q, f.nu)
    ev, obs = f.prepare().draw_observed(q)
    np.testing.assert_allclose(ev, ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(obs, ref_obs)


def test_prepare_is_idempotent_and_handles_empty_fields():
    rng = np.random.default_rng(10)
    f = random_field(rng, 60)
    q = rng.uniform(-10, 10, (50, 2))
    before = f.draw_observed(q)
    assert f.prepare() is f and f.prepare() is f
    after = f.draw_observed(q)
    np.testing.assert_array_equal(before[0], after[0])
    np.testing.assert_array_equal(before[1], after[1])
    for empty in (EvidenceField.empty("ego"), EvidenceField.empty("ego", gaussian=False)):
        ev, obs = empty.prepare().draw_observed(q)
        assert (ev == 0).all() and not obs.any()


def test_far_from_origin_field_keeps_float32_precision():
    """A field 40 m from its frame's origin (coop fields at the edge of the request grid)."""
    rng = np.random.default_rng(11)
    f0 = random_field(rng, 80, on_grid=True)
    shift = np.array([40.0, -36.0])
    f = EvidenceField(f0.centers + shift, f0.evidence, f0.sigmas, "ego")
    q = GridSpec.centered(8.0, 0.4).cell_centers()[::3] + shift
    ref, ref_obs = slow_draw(f.centers, f.evidence, f.sigmas, q, f.nu)
    ev, obs = f.draw_observed(q)
    np.testing.assert_allclose(ev, ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(obs, ref_obs)


def test_huge_sigmas_spread_evidence_flat_without_nan():
    """0.5 / sigma^2 underflows to 0 for absurd sigmas: the weight is 1 within nu, never NaN."""
    c = np.array([[0.0, 0.0], [0.4, 0.0]])
    f = EvidenceField(c, np.array([[2.0, 1.0], [0.5, 0.0]]), np.full((2, 4), 1e30), "ego")
    q = np.array([[0.1, 0.1], [1.9, 0.0], [2.3, 0.0], [9.0, 9.0]])
    ev, obs = f.draw_observed(q)
    assert np.isfinite(ev).all()
    np.testing.assert_allclose(ev, [[2.5, 1.0], [2.5, 1.0], [0.5, 0.0], [0.0, 0.0]])
    np.testing.assert_array_equal(obs, [True, True, True, False])
