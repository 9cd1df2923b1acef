"""Rate-adaptive answers: fitting a response to a byte budget, and the ego's estimator."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gevbev_core.cooperative import BudgetEstimator, FrameEvidence, Responder, fit_to_budget
from gevbev_core.cooperative.budget import certainty, own_map_candidates
from gevbev_core.cpm.encoding import encode_compact
from gevbev_core.cpm.keypoint_encoding import encode_keypoints
from gevbev_core.cpm.select import (
    CpmRequestData,
    CpmResponseData,
    LayerEvidence,
    Omitted,
    StageTwoShare,
    Strategy,
)
from gevbev_core.data.types import GridSpec
from gevbev_core.errors import ConfigError
from gevbev_core.evidential.field import EvidenceField, rasterize_shared
from gevbev_core.model.heads.keypoints import Keypoints
from tests.gevbev_core.cooperative.test_cooperative import _frame
from tests.gevbev_core.cpm.fields import rigid

GRID = GridSpec(0.4, 24, 20, -4.8, -4.0)  # small: the greedy reference encodes per cell
N = GRID.num_cells
MS = 1_000_000


def _request(budget: int = 0, stage_two: bool = True) -> CpmRequestData:
    rng = np.random.default_rng(5)
    return CpmRequestData(
        "ego", 7, 100, rigid(30.0, 1.0, 0.4), GRID, 0.5, Strategy.ALL,
        rng.random(N) < 0.6, rng.random(N) < 0.4, stage_two=stage_two, byte_budget=budget,
    )  # fmt: skip


def _layer(mask: np.ndarray, rng: np.random.Generator) -> LayerEvidence:
    cells = np.flatnonzero(mask & (rng.random(N) < 0.7)).astype(np.uint32)
    ev = rng.gamma(1.0, 3.0, (len(cells), 2)).astype(np.float32)
    return LayerEvidence(cells, ev)


def _response(request: CpmRequestData) -> CpmResponseData:
    rng = np.random.default_rng(6)
    kp = Keypoints(
        rng.normal(size=(100, 3)).astype(np.float32),
        rng.normal(size=(100, 16)).astype(np.float32),
        "coop",
    )
    share = StageTwoShare(np.ones((3, 7)), np.full(3, 0.5), kp)
    return CpmResponseData(
        "coop", "ego", 7, 100, rigid(31.0, 0.5, 0.6), 1.0,
        _layer(request.road_mask, rng), _layer(request.object_mask, rng), share,
    )  # fmt: skip


def size_of(request: CpmRequestData, r: CpmResponseData) -> int:
    """Wire bytes like the bridge's COMPACT message: fixed fields, both layers, the share."""
    n = 200 + sum(
        len(encode_compact(request.mask(layer), r.layer(layer).cells, r.layer(layer).evidence))
        for layer in ("road", "object")
    )
    if r.share is not None:
        n += 32 * len(r.share.boxes)
        if r.share.keypoints is not None:
            n += len(encode_keypoints(r.share.keypoints))
    return n


def _greedy_cells(request: CpmRequestData, response: CpmResponseData, budget: int) -> int:
    """The reference: add cells one by one, most certain first, while the response fits."""
    full = [(float(c), i, j) for i, layer in enumerate((response.road, response.object))
            for j, c in enumerate(certainty(layer))]  # fmt: skip
    full.sort(key=lambda t: (-t[0], t[1], t[2]))
    keep: list[list[int]] = [[], []]
    best = 0
    for k, (_, i, j) in enumerate(full, 1):
        keep[i].append(j)
        layers = [
            LayerEvidence(layer.cells[sorted(rows)], layer.evidence[sorted(rows)])
            for layer, rows in zip((response.road, response.object), keep, strict=True)
        ]
        trial = CpmResponseData(
            response.sender_id, response.ego_id, response.request_seq, response.stamp_ns,
            response.t_map_from_sender, response.u_coop, layers[0], layers[1],
            StageTwoShare(response.share.boxes, response.share.scores, None)
            if response.share else None,
        )  # fmt: skip
        if size_of(request, trial) <= budget:
            best = k
    return best


def test_fit_to_budget_keeps_the_most_certain_cells_and_says_what_it_left_out() -> None:
    request = _request()
    response = _response(request)
    full = size_of(request, response)
    same, none = fit_to_budget(response, 0, lambda r: size_of(request, r))
    assert same is response and none == Omitted() and not none.any
    same, none = fit_to_budget(response, full, lambda r: size_of(request, r))
    assert same is response and not none.any
    no_kp = size_of(request, fit_to_budget(response, full - 1, lambda r: size_of(request, r))[0])
    assert no_kp < full  # the keypoints go first
    n = len(response.road) + len(response.object)
    for budget in (no_kp, no_kp - 1, no_kp // 2, no_kp // 5, 300, 100):
        fitted, omitted = fit_to_budget(response, budget, lambda r: size_of(request, r))
        size = size_of(request, fitted)
        kept = len(fitted.road) + len(fitted.object)
        assert omitted.keypoints and fitted.share is not None and fitted.share.keypoints is None
        assert len(fitted.share.boxes) == 3  # proposals always go
        assert omitted.road == len(response.road) - len(fitted.road)
        assert omitted.object == len(response.object) - len(fitted.object)
        if budget >= no_kp:
            assert kept == n and not (omitted.road or omitted.object)
            continue
        if kept:
            assert size <= budget
        # the most certain cells: nothing left out is more certain than what was kept
        for layer, got in (("road", fitted.road), ("object", fitted.object)):
            src = response.layer(layer)
            assert np.isin(got.cells, src.cells).all()
            np.testing.assert_array_equal(
                got.evidence, src.evidence[np.isin(src.cells, got.cells)]
            )
        kept_c = np.concatenate([certainty(fitted.road), certainty(fitted.object)])
        all_c = np.concatenate([certainty(response.road), certainty(response.object)])
        if kept:
            assert np.sort(all_c)[::-1][kept - 1] == pytest.approx(kept_c.min())
        # close to the greedy reference (the cut shrinks by its overshoot, not cell by cell)
        if budget in (no_kp // 2, 300):
            want = _greedy_cells(request, response, budget)
            assert 0.9 * want <= kept <= want, (budget, kept, want)


def test_responder_honours_the_budget_with_a_size_function() -> None:
    request = _request()
    frame = _frame(100)
    full = Responder("coop").answer(request, frame)
    assert full is not None
    sized = Responder("coop", size_of=size_of)
    empty = replace(full, road=LayerEvidence(), object=LayerEvidence())
    budget = (size_of(request, full) + size_of(request, empty)) // 2

    small = sized.answer(replace(request, byte_budget=budget), frame)
    assert small is not None and size_of(request, small) <= budget
    assert small.omitted.road + small.omitted.object > 0
    assert len(small.road) + len(small.object) + small.omitted.road + small.omitted.object == (
        len(full.road) + len(full.object)
    )
    unlimited = sized.answer(request, frame)
    assert unlimited is not None and not unlimited.omitted.any


def _simulate(
    rate_bps: float,
    have: int,
    frames: int,
    *,
    loss_every: int = 0,
    answer_ms: float = 5.0,
    stamped: bool = True,
) -> tuple[list[bool], BudgetEstimator]:
    """A link of rate_bps shared by two CAVs that each have `have` bytes to say, answering
    answer_ms after the request (their CPU: sent then, stamped or not), arrival = sent + 2 x
    bytes / rate. Per frame whether the deadline (100 ms) held, and the estimator."""
    est = BudgetEstimator()
    met = []
    for f in range(frames):
        budget = est.budget()
        size = have if budget == 0 else min(have, budget)
        sent = int(answer_ms * 1e6)
        arrival = int(sent + 2 * size * 8 / rate_bps * 1e9)
        lost = bool(loss_every) and f % loss_every == loss_every - 1
        ok = arrival <= 100_000_000 and not lost
        met.append(ok)
        one = (sent if stamped else 0, arrival, size)
        # a late answer came after the deadline closed the request: the ego never learns it
        arrivals = [one] * (1 if lost else 2) if arrival <= 100_000_000 else []
        est.observe(opened_ns=0, deadline_ns=100_000_000, arrivals=arrivals, complete=ok)
    return met, est


def test_budget_estimator_learns_what_the_link_delivers_by_the_deadline() -> None:
    # 6 Mbit/s, 300 KB to say each: unlimited, a frame takes 0.8 s; the budget learns ~20 KB
    met, _ = _simulate(6e6, 300_000, 40)
    assert not met[0] and all(met[15:])
    # a fast link with little to say: never limiting
    assert all(_simulate(1e9, 20_000, 20)[0])
    # every 10th request incomplete (an answer lost): the budget halves, then recovers
    met, _ = _simulate(6e6, 300_000, 60, loss_every=10)
    assert sum(met[20:]) >= 36
    est = BudgetEstimator()
    assert est.budget() == 0
    assert est.observe(opened_ns=0, deadline_ns=100, arrivals=[], complete=False) == 32768
    assert est.observe(opened_ns=0, deadline_ns=100, arrivals=[], complete=False) == 16384
    with pytest.raises(ConfigError, match="target"):
        BudgetEstimator(target=0.0)


def test_budget_estimator_leaves_the_cavs_answer_time_out_of_the_link_time() -> None:
    # The CAVs need 40 ms to answer: the link has what is left of the target share (60 - 40 ms
    # = 20 ms: 2 x 7.5 KB at 6 Mbit/s); the estimator settles there and meets the deadline.
    met, est = _simulate(6e6, 300_000, 40, answer_ms=40.0)
    assert all(met[15:]) and 7_000 < est.budget() <= 7_500 and est.cpu_bound == 0
    # Near it, one observation lands on it: from 8 KB (link part 21.3 ms after 40 ms of
    # answering) the link's part alone scales the budget to exactly 7.5 KB; unstamped, the
    # whole wait counts as link time and the budget stays above what fits.
    stamped, blind = BudgetEstimator(initial_bytes=8_000), BudgetEstimator(initial_bytes=8_000)
    arrival = int(40e6 + 2 * 8_000 * 8 / 6e6 * 1e9)
    for e, sent in ((stamped, 40_000_000), (blind, 0)):
        e.observe(
            opened_ns=0, deadline_ns=100_000_000, arrivals=[(sent, arrival, 8_000)] * 2,
            complete=True,
        )  # fmt: skip
    assert stamped.budget() == 7_500 and blind.budget() > 7_800
    # Answering alone takes 70 ms of a 60 ms target: counted; the budget shrinks (a smaller
    # budget is a shorter answer for a CAV that narrows its draw) and the link part fits.
    met, est = _simulate(6e6, 300_000, 20, answer_ms=70.0)
    assert est.cpu_bound >= 10 and est.budget() == est.floor_bytes and all(met[-5:])
    # A sender clock ahead of the ego's (published "after" it arrived): counted as unstamped
    ahead, plain = BudgetEstimator(initial_bytes=8_000), BudgetEstimator(initial_bytes=8_000)
    ahead.observe(opened_ns=0, deadline_ns=100, arrivals=[(90, 50, 8_000)], complete=True)
    plain.observe(opened_ns=0, deadline_ns=100, arrivals=[(0, 50, 8_000)], complete=True)
    assert ahead.budget() == plain.budget() and ahead.cpu_bound == 0


def test_a_late_answer_teaches_the_budget_what_the_link_carried() -> None:
    # The link carries a third of its nominal 6 Mbit/s (protocol overhead), two CAVs answer
    # 45 ms after the request: a first budget of 22.5 KB is late. Halving alone
    # (answers after the close unseen) needs two more late requests; the late answers' own
    # timing puts the second budget where it fits.
    def link_ms(size: int) -> float:
        return 3 * 2 * size * 8 / 6e6 * 1e3

    for learn_late, misses in ((False, 2), (True, 1)):
        est, missed = BudgetEstimator(initial_bytes=22_500), 0
        for frame in range(6):
            opened, size = frame * 200 * MS, est.budget()
            sent, arrival = opened + 45 * MS, opened + int((45 + link_ms(size)) * MS)
            late = arrival > opened + 100 * MS
            missed += late
            both = [(sent, arrival, size)] * 2
            est.observe(
                opened_ns=opened, deadline_ns=opened + 100 * MS, arrivals=[] if late else both,
                complete=not late,
            )  # fmt: skip
            if late and learn_late:
                for _ in range(2):
                    est.observe_late(
                        opened_ns=opened, deadline_ns=opened + 100 * MS, sent_ns=sent,
                        arrival_ns=arrival, wire_bytes=size,
                    )  # fmt: skip
        assert missed == misses, learn_late
    # 22.5 KB in 180 ms after 45 ms of answering: 22.5 KB x (60 - 45) / 180 ms = 1,875 bytes
    est = BudgetEstimator(initial_bytes=22_500)
    late = {"opened_ns": 0, "deadline_ns": 100 * MS, "sent_ns": 45 * MS, "wire_bytes": 22_500}
    assert est.observe_late(arrival_ns=225 * MS, **late) == 1_875
    assert est.observe_late(arrival_ns=60 * MS, **late) == 1_875  # only down
    # the CAV alone took the target share: bytes would not have helped, unchanged
    slow = BudgetEstimator(initial_bytes=8_000)
    assert slow.observe_late(**{**late, "sent_ns": 70 * MS}, arrival_ns=120 * MS) == 8_000
    assert BudgetEstimator().observe_late(arrival_ns=225 * MS, **late) == 0  # unlimited stays


def test_budget_estimator_starts_from_a_known_link_rate() -> None:
    # 6 Mbit/s, 100 ms, two CAVs: each may send its half of what a third of the rate carries
    # in the half of 60 % of 100 ms that the answers are assumed to leave
    est = BudgetEstimator.for_link(6e6, 0.1, 2)
    assert est.budget() == 3_750
    assert BudgetEstimator.for_link(0.0, 0.1, 2).budget() == 0  # unknown rate: unlimited
    assert BudgetEstimator(initial_bytes=10).budget() == est.floor_bytes
    with pytest.raises(ConfigError, match="initial_bytes"):
        BudgetEstimator(initial_bytes=-1)


def _lattice_frame(own_grid: GridSpec | None) -> FrameEvidence:
    """A CAV's frame whose road and object fields have their centres on the cells of its own
    0.4 m map (as the distribution head puts them), its pose not the identity."""
    rng = np.random.default_rng(11)
    own = GridSpec.centered(6.0, 0.4)
    centres = own.cell_centers()[rng.random(own.num_cells) < 0.5]
    n = len(centres)
    sig = rng.uniform(0.2, 0.7, (n, 4)).astype(np.float32)
    road, obj = (
        EvidenceField(centres, rng.gamma(0.6, 2.0, (n, 2)).astype(np.float32), sig, "coop")
        for _ in range(2)
    )
    return FrameEvidence(100, rigid(31.0, 0.5, 0.6), road, obj, None, own_grid)


def test_a_budgeted_answer_draws_the_cells_its_own_map_ranks_first() -> None:
    request = _request()
    ranked, exact = _lattice_frame(GridSpec.centered(6.0, 0.4)), _lattice_frame(None)
    full = Responder("coop").answer(request, exact)
    assert full is not None and len(full.road) > 100 and len(full.object) > 100
    want = {
        layer: dict(
            zip(full.layer(layer).cells.tolist(), full.layer(layer).evidence.tolist(), strict=True)
        )
        for layer in ("road", "object")
    }
    empty = replace(full, road=LayerEvidence(), object=LayerEvidence())
    for share in (0.15, 0.3):
        budget = int(
            size_of(request, empty) + share * (size_of(request, full) - size_of(request, empty))
        )
        small = Responder("coop", size_of=size_of).answer(
            replace(request, byte_budget=budget), ranked
        )
        reference = Responder("coop", size_of=size_of).answer(
            replace(request, byte_budget=budget), exact
        )
        assert small is not None and reference is not None
        assert size_of(request, small) <= budget and small.omitted.road + small.omitted.object > 0
        # ranked on the own map: what it sent and left out are the own map's candidates
        assert vars(ranked).get("own_certainty") is not None
        cands = own_map_candidates(
            request, ranked.own_certainty, ranked.own_grid,
            np.linalg.inv(ranked.t_map_from_sensor) @ request.t_map_from_ego, 1.0,
        )  # type: ignore[arg-type]  # fmt: skip
        for (cells, _), layer in zip(cands, ("road", "object"), strict=True):
            sent = small.layer(layer).cells
            assert np.isin(sent, cells).all()
            assert len(sent) + getattr(small.omitted, layer) == len(cells)
        # what it sends is drawn exactly, as the unbudgeted answer has it
        for layer in ("road", "object"):
            got = small.layer(layer)
            assert len(got) > 0
            np.testing.assert_array_equal(
                got.evidence, np.asarray([want[layer][c] for c in got.cells.tolist()], np.float32)
            )
        # and about as certain as ranking every cell by its exact draw
        mass = [
            float(sum(certainty(r.layer(x)).sum() for x in ("road", "object")))
            for r in (small, reference)
        ]
        assert mass[0] >= 0.9 * mass[1], mass
    # a budget that holds everything: exactly the unbudgeted answer (every requested cell drawn)
    roomy = Responder("coop", size_of=size_of).answer(
        replace(request, byte_budget=2 * size_of(request, full)), ranked
    )
    assert roomy is not None and not roomy.omitted.any
    for layer in ("road", "object"):
        np.testing.assert_array_equal(roomy.layer(layer).cells, full.layer(layer).cells)


def test_own_rasters_rank_as_a_fresh_rasterization_and_are_used_at_add_frame() -> None:
    grid = GridSpec.centered(6.0, 0.4)
    fresh = _lattice_frame(grid)
    assert fresh.road is not None and fresh.object is not None
    rasters = rasterize_shared([fresh.road, fresh.object], grid)
    given = replace(fresh, own_rasters=rasters)
    assert fresh.own_certainty is not None and given.own_certainty is not None
    for a, b in zip(fresh.own_certainty, given.own_certainty, strict=True):
        np.testing.assert_array_equal(a, b)
        assert (a > 0).sum() > 100  # a real raster, not an empty one
    # a frame that brings its rasters is ranked when it is added, before any budget came
    responder = Responder("coop", size_of=size_of)
    with_rasters = replace(_lattice_frame(grid), own_rasters=rasters)
    responder.add_frame(with_rasters)
    assert vars(with_rasters).get("own_certainty") is not None
    without = _lattice_frame(grid)
    responder.add_frame(without)
    assert vars(without).get("own_certainty") is None  # no budget yet: left for later


def test_a_budget_the_share_alone_fills_draws_no_cell(monkeypatch: pytest.MonkeyPatch) -> None:
    grid = GridSpec.centered(6.0, 0.4)
    kp = Keypoints(np.zeros((30, 3), np.float32), np.ones((30, 8), np.float32), "coop")
    busy = replace(
        _lattice_frame(grid), share=StageTwoShare(np.ones((60, 7)), np.full(60, 0.5), kp)
    )
    request = _request()
    bare = replace(
        Responder("coop").answer(request, busy), road=LayerEvidence(), object=LayerEvidence()
    )
    no_kp = replace(bare, share=StageTwoShare(np.ones((60, 7)), np.full(60, 0.5), None))
    budget = size_of(request, no_kp) - 1  # the proposals alone overfill it
    drawn: list[int] = []
    original = Responder._draw

    def counting(self: Responder, req: CpmRequestData, *args: object) -> CpmResponseData:
        drawn.append(int(req.road_mask.sum() + req.object_mask.sum()))
        return original(self, req, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(Responder, "_draw", counting)
    got = Responder("coop", size_of=size_of).answer(replace(request, byte_budget=budget), busy)
    assert drawn == [0]  # no cell drawn
    assert got is not None and len(got.road) == len(got.object) == 0
    assert got.share is not None and got.share.keypoints is None and len(got.share.boxes) == 60
    # what drawing every cell and cutting would have sent, and the candidates left out
    monkeypatch.setattr(Responder, "_draw", original)
    cut, _ = fit_to_budget(
        Responder("coop").answer(request, busy), budget, lambda r: size_of(request, r)
    )  # type: ignore[arg-type]
    assert len(cut.road) == len(cut.object) == 0 and cut.share is not None
    np.testing.assert_array_equal(cut.share.boxes, got.share.boxes)
    assert busy.own_certainty is not None
    cands = own_map_candidates(
        request, busy.own_certainty, grid,
        np.linalg.inv(busy.t_map_from_sensor) @ request.t_map_from_ego, 1.0,
    )  # fmt: skip
    assert (got.omitted.road, got.omitted.object) == tuple(len(c) for c, _ in cands)
    assert got.omitted.keypoints and got.omitted.road > 0
    # 300 bytes beside the proposals: the cells drawn are sized to those 300, not the budget
    monkeypatch.setattr(Responder, "_draw", counting)
    drawn.clear()
    roomy = budget + 1 + 300
    got = Responder("coop", size_of=size_of).answer(replace(request, byte_budget=roomy), busy)
    assert got is not None and len(got.road) + len(got.object) > 0
    assert size_of(request, got) <= roomy
    assert drawn[0] == 0 and 0 < drawn[1] <= 1.5 * 300 + 1, drawn
