"""Dense-stencil rasterization of on-lattice fields against the double loop and the pair path."""

from __future__ import annotations

import numpy as np
import pytest

from gevbev_core.data.types import GridSpec
from gevbev_core.evidential import EvidenceField, rasterize_shared
from gevbev_core.evidential.field import BOUNDARY_TOL
from gevbev_core.evidential.lattice import rasterize_on_lattice
from tests.gevbev_core.evidential.test_field import slow_draw


def lattice_fields(rng, grid: GridSpec, n: int, margin: int = 7) -> list[EvidenceField]:
    """Two fields (road, object) with the same n centres on the cell centres of `grid` grown
    by `margin` cells (so some lie outside it, some beyond nu), random evidence and sigmas."""
    w, h = grid.width + 2 * margin, grid.height + 2 * margin
    cells = rng.choice(w * h, n, replace=False)
    col, row = cells % w - margin, cells // w - margin
    xy = np.stack(
        [
            grid.origin_x + (col + 0.5) * grid.resolution,
            grid.origin_y + (row + 0.5) * grid.resolution,
        ],
        axis=1,
    )
    out = []
    for _ in range(2):
        e = rng.uniform(0, 5, (n, 2)) * (rng.random((n, 1)) > 0.1)
        s = rng.uniform(0.1, 2.0, (n, 4))
        out.append(EvidenceField(xy, e, s, "cav"))
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_lattice_raster_matches_double_loop(seed):
    rng = np.random.default_rng(seed)
    grid = GridSpec(0.4, 24, 20, -5.2, -3.6)
    fields = lattice_fields(rng, grid, 120)
    fast = rasterize_on_lattice(fields, grid)
    assert fast is not None
    assert [len(r[0]) for r in rasterize_shared(fields, grid)] == [len(r[0]) for r in fast]
    for f, (idx, ev) in zip(fields, fast, strict=True):
        ref, ref_obs = slow_draw(f.centers, f.evidence, f.sigmas, grid.cell_centers(), f.nu)
        assert idx.dtype == np.uint32 and ev.dtype == np.float32 and ev.shape == (len(idx), 2)
        np.testing.assert_array_equal(idx, np.flatnonzero(ref_obs))
        np.testing.assert_allclose(ev, ref[ref_obs], rtol=1e-4, atol=1e-6)


def test_lattice_raster_far_out_decides_exact_nu_pairs_as_the_pair_path():
    """50 m from the origin float32 rounding (~4e-6 m) is larger than 1e-6 x nu: the pair
    path must still leave the pairs at exactly nu (3 x 4 cells of 0.4 m) out, as the stencil
    does; then both agree on every observed cell and its evidence."""
    rng = np.random.default_rng(3)
    grid = GridSpec.centered(50.0, 0.4)
    band = GridSpec(0.4, 30, 30, 38.0, -50.0)  # the far corner of the same lattice
    (road, obj) = lattice_fields(rng, band, 300, margin=0)
    fast = rasterize_on_lattice([road, obj], grid)
    assert fast is not None
    cells = grid.cell_centers()
    for f, (idx, ev) in zip((road, obj), fast, strict=True):
        pair_ev, pair_obs = f.draw_observed(cells)
        np.testing.assert_array_equal(idx, np.flatnonzero(pair_obs))
        np.testing.assert_allclose(ev, pair_ev[idx], rtol=1e-4, atol=1e-6)


def test_fields_off_the_lattice_take_the_pair_path():
    rng = np.random.default_rng(4)
    grid = GridSpec(0.4, 20, 20, -4.0, -4.0)
    on = lattice_fields(rng, grid, 60)
    shifted = EvidenceField(on[0].centers + 0.05, on[0].evidence, on[0].sigmas, "cav")
    doubled = EvidenceField(
        np.concatenate([on[0].centers, on[0].centers[:1]]),
        np.concatenate([on[0].evidence, on[0].evidence[:1]]),
        np.concatenate([on[0].sigmas, on[0].sigmas[:1]]),
        "cav",
    )
    cellwise = EvidenceField(on[0].centers, on[0].evidence, None, "cav")
    other_centres = EvidenceField(on[0].centers[1:], on[1].evidence[1:], on[1].sigmas[1:], "cav")
    for fields in ([shifted], [doubled], [cellwise], [on[0], other_centres]):
        assert rasterize_on_lattice(fields, grid) is None
    for f in (shifted, doubled):  # still exact through the pair path
        idx, ev = f.rasterize(grid)
        ref, ref_obs = slow_draw(f.centers, f.evidence, f.sigmas, grid.cell_centers(), f.nu)
        np.testing.assert_array_equal(idx, np.flatnonzero(ref_obs))
        np.testing.assert_allclose(ev, ref[ref_obs], rtol=1e-5, atol=1e-6)


def test_empty_field_has_no_observed_cell():
    grid = GridSpec(0.4, 10, 10, -2.0, -2.0)
    ((idx, ev),) = rasterize_shared([EvidenceField.empty("cav")], grid)
    assert idx.shape == (0,) and ev.shape == (0, 2)


def test_lattice_tolerance_is_below_the_within_nu_margin():
    """A centre counts as on the lattice only when it is off by less than the "within nu"
    margin (nu x BOUNDARY_TOL): then stencil and pair path agree on every pair at nu."""
    rng = np.random.default_rng(8)
    grid = GridSpec(0.4, 20, 20, -4.0, -4.0)
    (f,) = lattice_fields(rng, grid, 80)[:1]
    margin = f.nu * BOUNDARY_TOL
    for shift, on in ((0.2 * margin, True), (3.0 * margin, False)):
        moved = EvidenceField(f.centers + np.float32(shift), f.evidence, f.sigmas, "cav")
        fast = rasterize_on_lattice([moved], grid)
        assert (fast is not None) == on, shift
        idx, ev = moved.rasterize(grid)
        pair_ev, pair_obs = moved.draw_observed(grid.cell_centers())
        np.testing.assert_array_equal(idx, np.flatnonzero(pair_obs))
        np.testing.assert_allclose(ev, pair_ev[idx], rtol=1e-4, atol=1e-6)


def test_absurd_sigmas_give_finite_evidence_on_both_paths():
    grid = GridSpec(0.4, 10, 10, -2.0, -2.0)
    centres = grid.cell_centers()[[11, 12, 55]]
    sigmas = np.array([[1e-25] * 4, [1e30] * 4, [0.5] * 4])
    f = EvidenceField(centres, np.array([[2.0, 1.0], [3.0, 4.0], [1.0, 1.0]]), sigmas, "cav")
    idx, ev = f.rasterize(grid)
    assert rasterize_on_lattice([f], grid) is not None
    pair_ev, pair_obs = f.draw_observed(grid.cell_centers())
    assert np.isfinite(ev).all() and np.isfinite(pair_ev).all()
    np.testing.assert_array_equal(idx, np.flatnonzero(pair_obs))
    # The huge-sigma centre adds its full evidence everywhere within nu, on both paths.
    far = int(np.flatnonzero(np.hypot(*(grid.cell_centers() - centres[1]).T) < 1.5)[0])
    assert ev[np.searchsorted(idx, far)][1] >= 4.0 and pair_ev[far][1] >= 4.0


@pytest.mark.parametrize("bad", [np.nan, np.inf, 1e39])
def test_non_finite_centres_are_refused(bad):
    c = np.array([[0.2, 0.2], [bad, 0.2]])
    with pytest.raises(ValueError, match="finite"):
        EvidenceField(c, np.ones((2, 2)), np.ones((2, 4)), "cav")
