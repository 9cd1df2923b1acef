"""Fusion at the ego against a per-cell evidence sum; late, duplicate, stale, share-all."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gevbev_core.cpm.accounting import request_bytes, response_bytes
from gevbev_core.cpm.encoding import decode_compact, encode_compact
from gevbev_core.cpm.fusion import GridEvidence, fuse, fuse_layer, share_all_request
from gevbev_core.cpm.select import (
    CpmRequestData,
    CpmResponseData,
    LayerEvidence,
    Strategy,
    make_request,
    make_response,
)
from gevbev_core.data.types import GridSpec
from gevbev_core.evidential import probs_uncertainty
from tests.gevbev_core.cpm.fields import GaussianField, rigid

GRID = GridSpec(0.4, 20, 15, -4.0, -3.0)
N = GRID.num_cells


def ego_layer(rng: np.random.Generator) -> GridEvidence:
    obs = rng.random(N) < 0.5
    ev = np.where(obs[:, None], rng.uniform(0, 4, (N, 2)), 0).astype(np.float32)
    return GridEvidence(ev, obs)


def make_req(rng: np.random.Generator, deadline_ns: int | None = None) -> CpmRequestData:
    return CpmRequestData(
        ego_id="ego", seq=3, stamp_ns=100, t_map_from_ego=rigid(30.0, 1.0, 2.0), grid=GRID,
        u_threshold=0.5, strategy=Strategy.ALL, road_mask=rng.random(N) < 0.7,
        object_mask=rng.random(N) < 0.4, deadline_ns=deadline_ns,
    )  # fmt: skip


def answer(rng: np.random.Generator, mask: np.ndarray) -> LayerEvidence:
    req = np.flatnonzero(mask)
    cells = req[rng.random(req.size) < 0.5].astype(np.uint32)
    return LayerEvidence(cells, rng.uniform(0, 5, (cells.size, 2)).astype(np.float32))


def response(rng, request, sender: str, stamp_ns: int = 150, **kw) -> CpmResponseData:
    return CpmResponseData(
        sender_id=sender, ego_id=kw.get("ego_id", "ego"), request_seq=kw.get("seq", 3),
        stamp_ns=stamp_ns, t_map_from_sender=np.eye(4), u_coop=1.0,
        road=answer(rng, request.road_mask), object=answer(rng, request.object_mask),
    )  # fmt: skip


def reference(ego: GridEvidence, layers: list[LayerEvidence]):
    """Per-cell loop: e = e_ego + sum of every answer at that cell; Dirichlet p and u."""
    ev = np.zeros((N, 2))
    obs = np.zeros(N, bool)
    p = np.zeros((N, 2))
    u = np.zeros(N)
    for i in range(N):
        ev[i] = ego.evidence[i]
        obs[i] = ego.observed[i]
        for layer in layers:
            for c, e in zip(layer.cells.tolist(), layer.evidence, strict=True):
                if c == i:
                    ev[i] += e
                    obs[i] = True
        s = ev[i, 0] + 1 + ev[i, 1] + 1
        p[i] = (ev[i, 0] + 1) / s, (ev[i, 1] + 1) / s
        u[i] = 2 / s
    return ev, p, u, obs


def check(fused, ego: GridEvidence, layers: list[LayerEvidence]) -> None:
    ev, p, u, obs = reference(ego, layers)
    np.testing.assert_allclose(fused.evidence, ev, rtol=1e-6)
    np.testing.assert_allclose(fused.p, p, rtol=1e-6)
    np.testing.assert_allclose(fused.u, u, rtol=1e-6)
    np.testing.assert_array_equal(fused.observed, obs)
    assert fused.evidence.dtype == fused.p.dtype == fused.u.dtype == np.float32


def test_fusion_equals_direct_sum() -> None:
    rng = np.random.default_rng(0)
    req = make_req(rng)
    road, obj = ego_layer(rng), ego_layer(rng)
    rs = [response(rng, req, f"cav_{i}") for i in range(4)]
    out = fuse(req, road, obj, rs)
    check(out.road, road, [r.road for r in rs])
    check(out.object, obj, [r.object for r in rs])
    assert out.stats.used == 4 and out.stats.problems == ()
    assert out.stats.cells_by_sender == {r.sender_id: (len(r.road), len(r.object)) for r in rs}


def test_fusion_without_responses_is_the_ego() -> None:
    rng = np.random.default_rng(1)
    req = make_req(rng)
    road, obj = ego_layer(rng), ego_layer(rng)
    out = fuse(req, road, obj, [])
    np.testing.assert_array_equal(out.road.evidence, road.evidence)
    np.testing.assert_array_equal(out.object.observed, obj.observed)
    p, u = probs_uncertainty(road.evidence)  # the evidential package's Dirichlet
    np.testing.assert_allclose(out.road.u, u, rtol=1e-6)
    np.testing.assert_allclose(out.road.p, p, rtol=1e-6)
    assert out.stats.used == 0
    # an ego that observes nothing: u = 1, p = 0.5 everywhere
    blind = GridEvidence(np.zeros((N, 2), np.float32), np.zeros(N, bool))
    out = fuse(req, blind, blind, [])
    assert np.all(out.road.u == 1) and np.all(out.road.p == 0.5)


def test_late_duplicate_stale_invalid() -> None:
    rng = np.random.default_rng(2)
    req = make_req(rng, deadline_ns=200)
    road, obj = ego_layer(rng), ego_layer(rng)
    a = response(rng, req, "a", stamp_ns=150)
    b = response(rng, req, "b", stamp_ns=200)  # exactly at the deadline: in time
    late = response(rng, req, "c", stamp_ns=201)
    dup = response(rng, req, "a", stamp_ns=160)  # second answer of "a" for seq 3
    stale = response(rng, req, "d", seq=2)
    other_ego = response(rng, req, "e", ego_id="someone")
    bad = response(rng, req, "f")
    not_requested = np.flatnonzero(~req.road_mask)[:2].astype(np.uint32)
    bad = dataclasses.replace(bad, road=LayerEvidence(not_requested, np.ones((2, 2), np.float32)))
    nan = response(rng, req, "g")
    nan.object.evidence[:1] = np.nan
    out = fuse(req, road, obj, [a, b, late, dup, stale, other_ego, bad, nan])
    s = out.stats
    assert (s.used, s.late, s.duplicate, s.stale, s.invalid) == (2, 1, 1, 2, 2)
    assert s.used_index == (0, 1)  # which of the given responses were fused
    assert set(s.cells_by_sender) == {"a", "b"} and len(s.problems) == 6
    assert any("not requested" in p for p in s.problems)
    check(out.road, road, [a.road, b.road])
    check(out.object, obj, [a.object, b.object])
    # arrival times, when given, decide lateness instead of the senders' stamps
    out = fuse(req, road, obj, [a, late], arrival_ns=[250, 100])
    assert out.stats.late == 1 and set(out.stats.cells_by_sender) == {"c"}
    with pytest.raises(ValueError, match="arrival"):
        fuse(req, road, obj, [a], arrival_ns=[])


def test_share_all_equals_direct_draws() -> None:
    # Two coops with Gaussian fields; share-all = each coop's evidence at every ego cell
    # it observes with evidence > 0, computed here point by point.
    rng = np.random.default_rng(3)
    req = make_req(rng)
    road, obj = ego_layer(rng), ego_layer(rng)
    coops = []
    for k in range(2):
        f = GaussianField(rng.uniform(-3, 5, (25, 2)), rng.uniform(0, 3, (25, 2)))
        coops.append((f"cav_{k}", f, rigid(float(rng.uniform(-90, 90)), *rng.uniform(-1, 3, 2))))
    full = share_all_request(req)
    assert full.road_mask.all() and full.object_mask.all() and full.seq == req.seq
    rs = [make_response(full, f, f, t, sender_id=s, stamp_ns=0) for s, f, t in coops]
    out = fuse(full, road, obj, rs)
    xy = GRID.cell_centers()
    expect = road.evidence.astype(np.float64)
    for _, f, t_map_from_coop in coops:
        t = np.linalg.inv(t_map_from_coop) @ req.t_map_from_ego
        for i in range(N):
            q = (t @ [xy[i, 0], xy[i, 1], 0.0, 1.0])[:2].astype(np.float32)[None]
            if f.observed(q)[0]:
                expect[i] += f.draw(q)[0]
    np.testing.assert_allclose(out.road.evidence, expect, rtol=1e-5, atol=1e-6)
    assert out.stats.used == 2
    # the selective request answers a subset of the share-all cells
    sel = [make_response(req, f, f, t, sender_id=s, stamp_ns=0) for s, f, t in coops]
    for r_sel, r_all in zip(sel, rs, strict=True):
        assert set(r_sel.road.cells.tolist()) <= set(r_all.road.cells.tolist())


def test_end_to_end_through_compact_bytes() -> None:
    # Ego -> request -> coop answers -> COMPACT bytes -> decode -> fuse: close to exact fusion.
    rng = np.random.default_rng(4)
    road, obj = ego_layer(rng), ego_layer(rng)
    u = road.uncertainty()
    _, u_ref = probs_uncertainty(road.evidence)
    np.testing.assert_allclose(u, np.where(road.observed, u_ref, 1.0), rtol=1e-6)
    mask = make_request(u, None, 0.4)
    req = dataclasses.replace(make_req(rng), road_mask=mask, object_mask=mask.copy())
    f = GaussianField(rng.uniform(-3, 5, (25, 2)), rng.uniform(0, 3, (25, 2)))
    resp = make_response(req, f, f, rigid(10.0, 0.5, 0.0), sender_id="c", stamp_ns=0)
    sizes = response_bytes(req, resp)
    assert sizes["road"].float32 == 8 + 12 * len(resp.road)
    assert sizes["road"].paper == 8 * len(resp.road)
    assert set(request_bytes(req)) == {"road", "object"}
    layers = {}
    for name in ("road", "object"):
        layer = resp.layer(name)
        data = encode_compact(req.mask(name), layer.cells, layer.evidence)
        assert len(data) == sizes[name].compact
        layers[name] = LayerEvidence(*decode_compact(data, req.mask(name)))
    decoded = dataclasses.replace(resp, road=layers["road"], object=layers["object"])
    exact = fuse(req, road, obj, [resp])
    approx = fuse(req, road, obj, [decoded])
    np.testing.assert_array_equal(approx.road.observed, exact.road.observed)
    np.testing.assert_allclose(approx.road.evidence, exact.road.evidence, rtol=0.028, atol=1e-5)


def test_grid_evidence_from_source_and_validation() -> None:
    f = GaussianField(np.array([[0.0, 0.0]]), np.array([[2.0, 1.0]]))
    g = GridEvidence.from_source(f, GRID)
    xy = GRID.cell_centers().astype(np.float32)
    np.testing.assert_array_equal(g.observed, f.observed(xy))
    np.testing.assert_allclose(g.evidence, f.draw(xy))
    with pytest.raises(ValueError, match="finite"):
        GridEvidence(np.full((N, 2), np.nan, np.float32), np.ones(N, bool))
    with pytest.raises(ValueError, match="observed"):
        GridEvidence(np.zeros((N, 2), np.float32), np.ones(N - 1, bool))
    with pytest.raises(ValueError, match="ego_road"):
        fuse(make_req(np.random.default_rng(0)), GridEvidence(np.zeros((1, 2), np.float32),
             np.ones(1, bool)), g, [])  # fmt: skip


def test_missing_expected_senders() -> None:
    rng = np.random.default_rng(6)
    req = make_req(rng, deadline_ns=200)
    road, obj = ego_layer(rng), ego_layer(rng)
    a = response(rng, req, "a")
    late = response(rng, req, "b", stamp_ns=300)
    out = fuse(req, road, obj, [a, late], expected_senders=["a", "b", "c"])
    assert out.stats.missing == ("b", "c") and out.stats.late == 1


def test_fusion_of_touched_cells_is_bit_identical_to_whole_grid_float64() -> None:
    """Only answered cells are recomputed: the result equals summing the whole grid in
    float64 and taking the Dirichlet of every cell, bit for bit; the ego is not modified."""
    rng = np.random.default_rng(7)
    req = make_req(rng)
    road = ego_layer(rng)
    before = road.evidence.copy()
    layers = [response(rng, req, f"cav_{i}").road for i in range(3)] + [LayerEvidence()]
    fused = fuse_layer(road, layers)
    acc = road.evidence.astype(np.float64)
    for a in layers:
        acc[a.cells] += a.evidence
    ev = acc.astype(np.float32)
    alpha = ev.astype(np.float64) + 1.0
    s = alpha.sum(axis=1)
    np.testing.assert_array_equal(fused.evidence, ev)
    np.testing.assert_array_equal(fused.p, (alpha / s[:, None]).astype(np.float32))
    np.testing.assert_array_equal(fused.u, (2.0 / s).astype(np.float32))
    fused.p[:] = 0  # the fused arrays are the caller's, not views of the ego's cache
    np.testing.assert_array_equal(road.evidence, before)
    s_ego = (road.evidence.astype(np.float64) + 1.0).sum(axis=1)
    u_ego = np.where(road.observed, (2.0 / s_ego).astype(np.float32), np.float32(1))
    np.testing.assert_array_equal(road.uncertainty(), u_ego)
    assert road.uncertainty().dtype == np.float32


def test_grid_evidence_from_sources_equals_from_source_each() -> None:
    """A map's road and object layers share their centres: drawn in one search, same values."""
    from gevbev_core.evidential import EvidenceField

    rng = np.random.default_rng(13)
    centres = GRID.cell_centers()[rng.choice(N, 120, replace=False)].astype(np.float32)

    def layer() -> EvidenceField:
        ev = (rng.uniform(0, 3, (120, 2)) * (rng.random((120, 2)) > 0.3)).astype(np.float32)
        return EvidenceField(centres, ev, rng.uniform(0.1, 1.5, (120, 4)).astype(np.float32), "e")

    road, obj = layer(), layer()
    got = GridEvidence.from_sources([road, obj], GRID)  # on GRID's cells: the stencil path
    for g, f in zip(got, (road, obj), strict=True):
        ref = GridEvidence.from_source(f, GRID)
        np.testing.assert_allclose(g.evidence, ref.evidence, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(g.observed, ref.observed)
    # Off the grid's cells (another CAV's map): the shared neighbour search, exactly.
    off = [EvidenceField(f.centers + 0.1, f.evidence, f.sigmas, "e") for f in (road, obj)]
    for g, f in zip(GridEvidence.from_sources(off, GRID), off, strict=True):
        ref = GridEvidence.from_source(f, GRID)
        np.testing.assert_array_equal(g.evidence, ref.evidence)
        np.testing.assert_array_equal(g.observed, ref.observed)
    slow = GaussianField(np.array([[0.0, 0.0]]), np.array([[1.0, 2.0]]))  # not a field
    mixed = GridEvidence.from_sources([road, slow], GRID)
    np.testing.assert_allclose(mixed[0].evidence, got[0].evidence, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(mixed[1].observed, GridEvidence.from_source(slow, GRID).observed)
