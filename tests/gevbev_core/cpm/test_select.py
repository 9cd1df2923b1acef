"""Request and response masks on hand-made maps, the ego -> coop transform of cell centres."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gevbev_core.cpm.fusion import GridEvidence, fuse
from gevbev_core.cpm.select import (
    CpmRequestData,
    LayerEvidence,
    Strategy,
    answer_layer,
    make_request,
    make_response,
    planar,
    road_cells_in_frame,
)
from gevbev_core.data.types import BevRaster, GridSpec
from gevbev_core.evidential import EvidenceField
from tests.gevbev_core.cpm.fields import BoxField, GaussianField, rigid

# 4 x 4 cells of 1 m over [-2, 2]^2: centres at -1.5, -0.5, 0.5, 1.5; index = row * 4 + col.
G4 = GridSpec(1.0, 4, 4, -2.0, -2.0)
NOTHING = BoxField(1e9, 1e9, 1e9, 1e9)


def request(road: np.ndarray, obj: np.ndarray | None = None, t_map_from_ego=None, grid=G4):
    return CpmRequestData(
        ego_id="ego",
        seq=7,
        stamp_ns=1_000,
        t_map_from_ego=np.eye(4) if t_map_from_ego is None else t_map_from_ego,
        grid=grid,
        u_threshold=0.5,
        strategy=Strategy.ALL,
        road_mask=road,
        object_mask=road.copy() if obj is None else obj,
    )


def test_make_request_thresholds_and_cared() -> None:
    u = np.array([1.0, 0.5, 0.49, 0.0, 1.0, 0.7], np.float32)
    assert make_request(u, None, 0.5).tolist() == [True, True, False, False, True, True]
    cared = np.array([True, False, True, True, False, True])
    assert make_request(u, cared, 0.5).tolist() == [True, False, False, False, False, True]
    assert make_request(np.ones(6, np.float32), None, 0.9).all()  # all uncertain / unobserved
    assert not make_request(np.full(6, 0.1, np.float32), None, 0.5).any()  # all certain
    assert not make_request(u, np.zeros(6, bool), 0.0).any()  # empty map: no road at all
    assert make_request(np.zeros(0, np.float32), None, 0.5).shape == (0,)
    with pytest.raises(ValueError, match="cared"):
        make_request(u, cared[:3], 0.5)
    with pytest.raises(ValueError, match="u_threshold"):
        make_request(u, None, 1.5)


def road_reference(hd_map: BevRaster, grid: GridSpec, t: np.ndarray) -> np.ndarray:
    out = np.zeros(grid.num_cells, bool)
    g = hd_map.grid
    for r in range(grid.height):
        for c in range(grid.width):
            x = grid.origin_x + (c + 0.5) * grid.resolution
            y = grid.origin_y + (r + 0.5) * grid.resolution
            mx, my, _, _ = t @ np.array([x, y, 0.0, 1.0])
            mc = math.floor((mx - g.origin_x) / g.resolution)
            mr = math.floor((my - g.origin_y) / g.resolution)
            if 0 <= mc < g.width and 0 <= mr < g.height:
                out[r * grid.width + c] = hd_map.mask[mr, mc]
    return out


def test_road_cells_hand_made() -> None:
    # Map raster 2 m cells over [0, 20] x [0, 20]; road = the column band x in [10, 12).
    mask = np.zeros((10, 10), bool)
    mask[:, 5] = True
    hd = BevRaster(mask, GridSpec(2.0, 10, 10, 0.0, 0.0), "map")
    # Ego at (10.8, 5) facing +y: ego x -> map +y, ego y -> map -x. Ego cell centres
    # (x, y) land on map (10.8 - y, 5 + x): road needs 10 <= 10.8 - y < 12, i.e. y in
    # {-0.5, 0.5} = rows 1, 2; every column (map y in 3.5 .. 6.5, inside the map).
    t = rigid(90.0, 10.8, 5.0)
    got = road_cells_in_frame(hd, G4, t).reshape(4, 4)
    assert got[1:3].all() and not got[0].any() and not got[3].any()
    np.testing.assert_array_equal(got.ravel(), road_reference(hd, G4, t))
    # an ego far away from the map: nothing is road
    assert not road_cells_in_frame(hd, G4, rigid(0.0, 500.0, 0.0)).any()
    # empty HD map
    empty = BevRaster(np.zeros((10, 10), bool), hd.grid, "map")
    assert not road_cells_in_frame(empty, G4, t).any()
    with pytest.raises(ValueError, match="hd_map"):
        road_cells_in_frame(BevRaster(mask, hd.grid, "ego"), G4, t)


def test_road_cells_random_against_reference() -> None:
    rng = np.random.default_rng(0)
    for _ in range(10):
        hd = BevRaster(rng.random((30, 40)) < 0.4, GridSpec(0.5, 40, 30, -10.0, -5.0), "map")
        grid = GridSpec(0.4, 25, 20, -5.0, -4.0)
        t = rigid(float(rng.uniform(-180, 180)), *rng.uniform(-3, 8, 2))
        np.testing.assert_array_equal(
            road_cells_in_frame(hd, grid, t), road_reference(hd, grid, t)
        )


def test_response_coop_rotated_and_shifted() -> None:
    # Ego = map frame. Coop at map (10, 0), yawed +90 deg: a map point (x, y) is at
    # (y, 10 - x) in the coop frame. The coop has evidence in its box x in [0, 2],
    # y in [8, 9], i.e. ego y in [0, 2] and ego x in [1, 2]: cells (x 1.5, y 0.5) = row 2
    # col 3 = 11 and (x 1.5, y 1.5) = 15. Its evidence is (coop x, coop y).
    coop = BoxField(0.0, 2.0, 8.0, 9.0, value=lambda x, y: (x, y))
    t_map_from_coop = rigid(90.0, 10.0, 0.0)
    all_cells = np.ones(16, bool)
    resp = make_response(
        request(all_cells), coop, NOTHING, t_map_from_coop, sender_id="cav_2", stamp_ns=5
    )
    assert resp.road.cells.tolist() == [11, 15]
    np.testing.assert_allclose(resp.road.evidence, [[0.5, 8.5], [1.5, 8.5]], atol=1e-5)
    assert len(resp.object) == 0  # the object field observes nothing
    assert (resp.sender_id, resp.ego_id, resp.request_seq) == ("cav_2", "ego", 7)
    # only requested cells are answered
    partial = all_cells.copy()
    partial[15] = False
    resp = make_response(request(partial), coop, coop, t_map_from_coop, sender_id="c", stamp_ns=0)
    assert resp.road.cells.tolist() == [11] and resp.object.cells.tolist() == [11]
    # the ego itself moved: ego at map (1, 0), so ego (x, y) = map (x + 1, y) -> cells of
    # ego x = 0.5 (col 2), same rows
    resp = make_response(
        request(all_cells, t_map_from_ego=rigid(0.0, 1.0, 0.0)),
        coop,
        coop,
        t_map_from_coop,
        sender_id="c",
        stamp_ns=0,
    )
    assert resp.road.cells.tolist() == [10, 14]


def test_response_u_coop_threshold() -> None:
    # Evidence sum e at cell i is i: u = 2 / (2 + i); u < 1 from i = 1 on, u < 0.5 from i = 3.
    field = BoxField(-9, 9, -9, 9, value=lambda x, y: (0.0, float((y + 1.5) * 4 + (x + 1.5))))
    req = np.ones(16, bool)
    got = answer_layer(req, G4, np.eye(4), field, 1.0)
    assert got.cells.tolist() == list(range(1, 16))  # cell 0 has evidence 0: not answered
    got = answer_layer(req, G4, np.eye(4), field, 0.5)
    assert got.cells.tolist() == list(range(3, 16))  # u = 0.5 exactly at e = 2: not < 0.5
    with pytest.raises(ValueError, match="u_coop"):
        answer_layer(req, G4, np.eye(4), field, 0.0)


def test_response_no_overlap_empty_and_all_certain() -> None:
    # The coop sees only ego x > 30: nothing of the grid overlaps.
    far = GaussianField(np.array([[40.0, 0.0]]), np.array([[3.0, 1.0]]))
    resp = make_response(
        request(np.ones(16, bool)), far, far, np.eye(4), sender_id="c", stamp_ns=0
    )
    assert len(resp.road) == 0 and len(resp.object) == 0
    # the coop's map is empty (no centre points at all)
    empty = GaussianField(np.zeros((0, 2)), np.zeros((0, 2)))
    resp = make_response(
        request(np.ones(16, bool)), empty, empty, np.eye(4), sender_id="c", stamp_ns=0
    )
    assert len(resp.road) == 0
    # the ego is certain everywhere: nothing requested, nothing answered
    near = GaussianField(np.array([[0.0, 0.0]]), np.array([[3.0, 1.0]]))
    resp = make_response(
        request(np.zeros(16, bool)), near, near, np.eye(4), sender_id="c", stamp_ns=0
    )
    assert len(resp.road) == 0 and resp.road.cells.dtype == np.uint32


def test_response_gaussian_field_matches_reference() -> None:
    # A coop rotated by 37 deg: every answered cell carries the field drawn at the
    # transformed cell centre, computed here point by point.
    rng = np.random.default_rng(2)
    grid = GridSpec(0.4, 30, 25, -6.0, -5.0)
    centers = rng.uniform(-4, 6, (40, 2))
    field = GaussianField(centers, rng.uniform(0, 5, (40, 2)))
    t_map_from_ego = rigid(-20.0, 3.0, 1.0)
    t_map_from_coop = rigid(17.0, 4.0, -1.0)
    req = rng.random(grid.num_cells) < 0.6
    resp = make_response(
        request(req, req, t_map_from_ego, grid),
        field,
        field,
        t_map_from_coop,
        sender_id="c",
        stamp_ns=0,
    )
    t = np.linalg.inv(t_map_from_coop) @ t_map_from_ego
    xy = grid.cell_centers()
    expect_cells, expect_ev = [], []
    for i in np.flatnonzero(req):
        q = (t @ np.array([xy[i, 0], xy[i, 1], 0.0, 1.0]))[:2].astype(np.float32)[None]
        e = field.draw(q)[0]
        if field.observed(q)[0] and e.sum() > 0:
            expect_cells.append(i)
            expect_ev.append(e)
    assert len(expect_cells) > 50
    assert resp.road.cells.tolist() == expect_cells
    np.testing.assert_allclose(resp.road.evidence, np.array(expect_ev), rtol=1e-5, atol=1e-6)


def test_containers_validate() -> None:
    with pytest.raises(ValueError, match="strictly"):
        LayerEvidence(np.array([3, 3], np.uint32), np.zeros((2, 2), np.float32))
    with pytest.raises(ValueError, match="float32"):
        LayerEvidence(np.array([3], np.uint32), np.zeros((2, 2), np.float32))
    with pytest.raises(ValueError, match="road_mask"):
        request(np.ones(15, bool))
    with pytest.raises(ValueError, match="rigid"):
        request(np.ones(16, bool), t_map_from_ego=np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="layer"):
        request(np.ones(16, bool)).mask("lane")


def test_planar_takes_yaw_and_xy_only() -> None:
    a, b = math.radians(3.0), math.radians(-2.0)  # roll, pitch of a tilted sensor
    roll = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    pitch = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    t = rigid(40.0, 2.0, -3.0)
    t[:3, :3] = t[:3, :3] @ pitch @ roll
    t[2, 3] = 1.7
    rot, shift = planar(t)
    np.testing.assert_allclose(rot, rigid(40.0, 0, 0)[:2, :2], atol=1e-12)
    np.testing.assert_allclose(shift, [2.0, -3.0])


def test_response_with_the_real_evidence_field() -> None:
    rng = np.random.default_rng(5)
    grid = GridSpec(0.4, 30, 25, -6.0, -5.0)
    centers = rng.uniform(-4, 6, (60, 2)).astype(np.float32)
    ev = rng.uniform(0, 5, (60, 2)).astype(np.float32)
    real = EvidenceField(centers, ev, np.full((60, 4), 0.6, np.float32), "cav_1/lidar")
    ref = GaussianField(centers.astype(np.float64), ev.astype(np.float64), sigma=0.6, nu=2.0)
    req = request(rng.random(grid.num_cells) < 0.6, None, rigid(-20.0, 3.0, 1.0), grid)
    t_map_from_coop = rigid(17.0, 4.0, -1.0)
    got = make_response(req, real, real, t_map_from_coop, sender_id="c", stamp_ns=0)
    want = make_response(req, ref, ref, t_map_from_coop, sender_id="c", stamp_ns=0)
    assert len(want.road) > 50
    np.testing.assert_array_equal(got.road.cells, want.road.cells)
    np.testing.assert_allclose(got.road.evidence, want.road.evidence, rtol=1e-4, atol=1e-6)


def test_disjoint_views_request_response_fusion() -> None:
    # Ego sees (certainly) the left half x < 0, nothing on the right; coop A sees only the
    # right half, coop B only the ego's certain left half.
    xy = G4.cell_centers()
    left = xy[:, 0] < 0
    ego = GridEvidence(np.where(left[:, None], [5.0, 0.0], 0.0).astype(np.float32), left)
    u = ego.uncertainty()
    np.testing.assert_allclose(u, np.where(left, 2 / 7, 1.0), rtol=1e-6)
    mask = make_request(u, None, 0.5)
    assert np.flatnonzero(mask).tolist() == [2, 3, 6, 7, 10, 11, 14, 15]
    req = request(mask)
    right_coop = BoxField(0.0, 2.0, -2.0, 2.0, value=lambda x, y: (0.0, 3.0))
    left_coop = BoxField(-2.0, 0.0, -2.0, 2.0)
    a = make_response(req, right_coop, NOTHING, np.eye(4), sender_id="a", stamp_ns=0)
    b = make_response(req, left_coop, left_coop, np.eye(4), sender_id="b", stamp_ns=0)
    assert a.road.cells.tolist() == [2, 3, 6, 7, 10, 11, 14, 15] and len(a.object) == 0
    assert len(b.road) == 0 and len(b.object) == 0
    out = fuse(req, ego, ego, [a, b])
    assert out.road.observed.all() and out.object.observed.tolist() == left.tolist()
    np.testing.assert_allclose(out.road.evidence[~left], [[0.0, 3.0]] * 8)
    assert out.stats.cells_by_sender == {"a": (8, 0), "b": (0, 0)}


def test_cell_centres_of_some_cells_equal_the_whole_grid_rows() -> None:
    from gevbev_core.cpm.select import _cell_centers

    for grid in (GridSpec.centered(50.0, 0.4), GridSpec(0.3, 17, 9, -2.35, 1.1)):
        cells = np.flatnonzero(np.random.default_rng(0).random(grid.num_cells) < 0.4)
        np.testing.assert_array_equal(_cell_centers(grid, cells), grid.cell_centers()[cells])
        assert _cell_centers(grid, cells[:0]).shape == (0, 2)


def test_make_response_with_shared_centres_equals_each_layer_on_its_own() -> None:
    """Road and object fields of one prediction share their centres: make_response draws them
    in one search over the union of both requests, with the very same answer per layer."""
    from gevbev_core.cpm.select import answer_layer

    rng = np.random.default_rng(12)
    grid = GridSpec.centered(10.0, 0.4)
    cells = rng.choice(grid.num_cells, 300, replace=False)
    centres = grid.cell_centers()[cells].astype(np.float32)

    def layer() -> EvidenceField:
        ev = rng.uniform(0, 3, (300, 2)) * (rng.random((300, 2)) > 0.3)
        sig = rng.uniform(0.1, 1.5, (300, 4))
        return EvidenceField(centres, ev.astype(np.float32), sig.astype(np.float32), "coop")

    road, obj = layer(), layer()
    t_map_from_ego = np.eye(4)
    t_map_from_coop = np.eye(4)
    yaw = 0.6
    t_map_from_coop[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    t_map_from_coop[:2, 3] = [1.3, -0.7]
    request = CpmRequestData(
        ego_id="ego", seq=1, stamp_ns=5, t_map_from_ego=t_map_from_ego, grid=grid,
        u_threshold=0.5, strategy=Strategy.ALL, road_mask=rng.random(grid.num_cells) < 0.6,
        object_mask=rng.random(grid.num_cells) < 0.4,
    )  # fmt: skip
    got = make_response(request, road, obj, t_map_from_coop, sender_id="c", stamp_ns=5)
    t_coop_from_ego = np.linalg.inv(t_map_from_coop) @ t_map_from_ego
    for name, f in (("road", road), ("object", obj)):
        ref = answer_layer(request.mask(name), grid, t_coop_from_ego, f)
        assert len(ref) > 20
        np.testing.assert_array_equal(got.layer(name).cells, ref.cells)
        np.testing.assert_array_equal(got.layer(name).evidence, ref.evidence)
    other = EvidenceField(
        centres + np.float32(0.01), obj.evidence, obj.sigmas, "coop"
    )  # not shared
    got2 = make_response(request, road, other, t_map_from_coop, sender_id="c", stamp_ns=5)
    ref2 = answer_layer(request.object_mask, grid, t_coop_from_ego, other)
    np.testing.assert_array_equal(got2.object.cells, ref2.cells)
    np.testing.assert_array_equal(got2.object.evidence, ref2.evidence)
