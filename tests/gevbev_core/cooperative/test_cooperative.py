"""The nodes' cooperative core: planner, pending table, responder and fusion outcome."""

from __future__ import annotations

import numpy as np
import pytest

from gevbev_core.cooperative import (
    Admission,
    Answer,
    AnswerKind,
    AnswerTimes,
    Arrival,
    EgoView,
    FrameEvidence,
    Pending,
    PendingTable,
    RequestMode,
    RequestPlanner,
    Responder,
    fuse_boxes,
    fuse_pending,
)
from gevbev_core.cpm.fusion import GridEvidence, fuse
from gevbev_core.cpm.select import StageTwoShare, make_request, make_response
from gevbev_core.data.types import Boxes3D, GridSpec
from gevbev_core.errors import ConfigError
from gevbev_core.model.heads.det import late_fusion
from gevbev_core.model.heads.keypoints import Keypoints
from gevbev_core.model.heads.roi import RefinedBoxes
from tests.gevbev_core.cpm.fields import BoxField, rigid

GRID = GridSpec(0.4, 20, 15, -4.0, -3.0)
N = GRID.num_cells
T_EGO = rigid(30.0, 1.0, 0.4)


def ego_layer(rng: np.random.Generator) -> GridEvidence:
    obs = rng.random(N) < 0.5
    ev = np.where(obs[:, None], rng.uniform(0, 4, (N, 2)), 0).astype(np.float32)
    return GridEvidence(ev, obs)


def view(rng: np.random.Generator, road_cells: bool = True) -> EgoView:
    cells = rng.random(N) < 0.3 if road_cells else None
    return EgoView(100, T_EGO, GRID, ego_layer(rng), ego_layer(rng), cells)


def test_planner_asks_for_uncertain_cells_per_mode() -> None:
    rng = np.random.default_rng(0)
    v = view(rng)
    planner = RequestPlanner("ego", u_ego=0.4, deadline_ns=50, stage_two_mode=RequestMode.CPM_ALL)
    all_ = planner.plan(v, RequestMode.CPM_ALL, now_ns=1000)
    road = planner.plan(v, RequestMode.CPM_ROAD, now_ns=1000)
    share = planner.plan(v, RequestMode.SHARE_ALL, now_ns=1000)
    assert all_ is not None and road is not None and share is not None
    assert [r.seq for r in (all_, road, share)] == [1, 2, 3]
    np.testing.assert_array_equal(all_.road_mask, make_request(v.road.uncertainty(), None, 0.4))
    np.testing.assert_array_equal(
        road.object_mask, make_request(v.object.uncertainty(), v.road_cells, 0.4)
    )
    assert share.road_mask.all() and share.object_mask.all() and share.u_threshold == 0.0
    assert all_.deadline_ns == 1050 and all_.stamp_ns == 100
    assert [r.stage_two for r in (all_, road, share)] == [True, False, False]
    # without the HD map there is no CPM_road request; a changed u_ego takes effect at once
    assert planner.plan(view(rng, road_cells=False), RequestMode.CPM_ROAD) is None
    planner.u_ego = 1.0
    strict = planner.plan(v, RequestMode.CPM_ALL)
    assert strict is not None and strict.road_mask.sum() == (~v.road.observed).sum()
    planner.u_ego = 1.5
    with pytest.raises(ConfigError, match="u_ego"):
        planner.validate()


def _pending(planner: RequestPlanner, v: EgoView, now: int = 0) -> Pending:
    request = planner.plan(v, RequestMode.CPM_ALL, now_ns=now)
    assert request is not None
    return Pending("cpm_all", request, v, now)


def test_pending_table_closes_when_complete_or_due_and_tells_late_from_stray() -> None:
    rng = np.random.default_rng(1)
    v = view(rng)
    planner = RequestPlanner("ego", deadline_ns=50)
    table = PendingTable(["a", "b"])
    first, second = _pending(planner, v), _pending(planner, v)
    assert table.next_deadline_ns() is None  # nothing open: the ego's alarm is disarmed
    table.open(first)
    table.open(second)
    assert table.next_deadline_ns() == 50  # the earliest open deadline
    assert table.request(first.request.seq) is first.request
    assert table.add(1, Arrival("a", 10, None)) == (Admission.ADDED, None)
    state, done = table.add(1, Arrival("b", 20, None))
    assert state is Admission.COMPLETE and done is first and len(done.arrivals) == 2
    assert table.next_deadline_ns() == 50  # the complete one closed, the other still due
    assert table.due(49) == [] and table.due(50) == [second]
    assert table.next_deadline_ns() is None
    assert table.add(2, Arrival("a", 70, None)) == (Admission.LATE, None)
    closed = table.closed(2)
    assert closed is not None and closed.at_ns == 50
    assert table.add(99, Arrival("a", 70, None)) == (Admission.UNKNOWN, None)
    assert len(table) == 0


def _frame(stamp: int, share: StageTwoShare | None = None) -> FrameEvidence:
    road = BoxField(-2.0, 4.0, -2.0, 3.0)
    obj = BoxField(0.0, 2.0, 0.0, 2.0, lambda x, y: (3.0, 0.5))
    return FrameEvidence(stamp, rigid(31.0, 0.5, 0.6), road, obj, share)


def test_responder_waits_for_its_frame_and_answers_like_make_response() -> None:
    rng = np.random.default_rng(2)
    planner = RequestPlanner("ego", deadline_ns=None, stage_two_mode=RequestMode.CPM_ALL)
    v = EgoView(200, T_EGO, GRID, ego_layer(rng), ego_layer(rng), None)
    request = planner.plan(v, RequestMode.CPM_ALL)
    assert request is not None
    kp = Keypoints(np.zeros((4, 3), np.float32), np.ones((4, 8), np.float32), "coop")
    share = StageTwoShare(np.ones((2, 7)), np.ones(2), kp)
    responder = Responder("coop", u_coop=0.9)
    assert responder.submit(request) == []  # frame 200 not processed yet
    assert responder.add_frame(_frame(100, share)) == []  # an older one: still waiting
    (answer,) = responder.add_frame(_frame(200, share))
    assert answer.kind is AnswerKind.ANSWERED and answer.response is not None
    f = _frame(200)
    want = make_response(
        request, f.road, f.object, f.t_map_from_sensor, 0.9, sender_id="coop", stamp_ns=200
    )  # type: ignore[arg-type]
    for layer in ("road", "object"):
        np.testing.assert_array_equal(answer.response.layer(layer).cells, want.layer(layer).cells)
        np.testing.assert_array_equal(
            answer.response.layer(layer).evidence, want.layer(layer).evidence
        )
    assert answer.response.share is not None and answer.response.share.keypoints is kp
    # a request without stage two gets the proposals only; one between frames the older frame
    no_s2 = planner.plan(EgoView(150, T_EGO, GRID, v.road, v.object), RequestMode.SHARE_ALL)
    assert no_s2 is not None
    (older,) = responder.submit(no_s2)
    assert older.kind is AnswerKind.OLDER_FRAME and older.response is not None
    assert older.response.stamp_ns == 100 and older.response.share is not None
    assert older.response.share.keypoints is None and len(older.response.share.boxes) == 2
    early = planner.plan(EgoView(50, T_EGO, GRID, v.road, v.object), RequestMode.SHARE_ALL)
    assert early is not None
    assert [a.kind for a in responder.submit(early)] == [AnswerKind.TOO_OLD]
    own = Responder("ego")
    assert [a.kind for a in own.submit(request)] == [AnswerKind.OWN]


def test_responder_skips_requests_for_others_and_bounds_its_queue() -> None:
    rng = np.random.default_rng(3)
    planner = RequestPlanner("ego", deadline_ns=None, recipients=("x",))
    v = EgoView(500, T_EGO, GRID, ego_layer(rng), ego_layer(rng))
    responder = Responder("coop", max_waiting=2)
    assert [a.kind for a in responder.submit(planner.plan(v, RequestMode.SHARE_ALL))] == [  # type: ignore[arg-type]
        AnswerKind.NOT_FOR_ME
    ]
    planner.recipients = ()
    waiting = [planner.plan(v, RequestMode.SHARE_ALL) for _ in range(3)]
    out = [a for r in waiting for a in responder.submit(r)]  # type: ignore[arg-type]
    assert [(a.kind, a.request.seq) for a in out] == [(AnswerKind.DROPPED, waiting[0].seq)]  # type: ignore[union-attr]
    nothing = FrameEvidence(500, np.eye(4), None, None)
    assert [a.kind for a in responder.add_frame(nothing)] == [AnswerKind.NO_EVIDENCE] * 2


def test_answer_times_sum_the_stages_of_each_published_answer() -> None:
    rng = np.random.default_rng(4)
    planner = RequestPlanner("ego", deadline_ns=None)
    request = planner.plan(
        EgoView(700, T_EGO, GRID, ego_layer(rng), ego_layer(rng)), RequestMode.SHARE_ALL
    )
    assert request is not None
    times = AnswerTimes()
    times.record(
        Answer(request, AnswerKind.ANSWERED, waited_s=0.010, answer_s=0.002), 0.003, 0.001, 900
    )
    times.record(Answer(request, AnswerKind.OLDER_FRAME, answer_s=0.004), 0.0, 0.002, 400)
    np.testing.assert_allclose(times.total_ms, [16.0, 6.0])
    assert list(times.stages_ms) == ["queued", "make_response", "message", "publish"]
    np.testing.assert_allclose(times.stages_ms["queued"], [10.0, 0.0])
    np.testing.assert_allclose(times.stages_ms["publish"], [1.0, 2.0])
    assert times.published == [("ego", request.seq, 900), ("ego", request.seq, 400)]


def test_fuse_pending_fuses_what_fits_and_counts_the_rest() -> None:
    rng = np.random.default_rng(4)
    v = view(rng)
    pending = _pending(RequestPlanner("ego", deadline_ns=50), v, now=0)
    request = pending.request
    answers = []
    for sender in ("a", "b"):
        responder = Responder(sender)
        responder.add_frame(_frame(100))
        answers += responder.submit(request)
    good, late_answer = answers
    assert good.response is not None
    pending.arrivals += [
        Arrival("a", 20, good.response),
        Arrival("c", 25, None, problem="CpmResponse.sender_pose: not a rigid 4x4 transform"),
        Arrival("b", 60, late_answer.response),
    ]
    out = fuse_pending(pending, 60, expected=["a", "b", "c"])
    want = fuse(
        request, v.road, v.object, [good.response, late_answer.response],
        arrival_ns=[20, 60], expected_senders=["a", "b", "c"],
    )  # fmt: skip
    np.testing.assert_array_equal(out.result.road.evidence, want.road.evidence)
    assert [a.sender_id for a in out.used] == ["a"]
    assert out.result.stats.late == 1 and out.invalid == 1
    assert out.result.stats.missing == ("b", "c")
    assert any("rigid 4x4" in line for line in out.problems)


def _box(x: float, y: float, yaw: float = 0.0) -> list[float]:
    return [x, y, -1.0, 4.4, 2.0, 1.6, yaw]


def test_fuse_boxes_is_late_fusion_then_stage_two_on_the_moved_keypoints() -> None:
    rng = np.random.default_rng(5)
    t_coop = rigid(3.0, -1.0, 0.3)
    own = StageTwoShare(
        np.array([_box(8.0, 2.0), _box(-5.0, 4.0)]),
        np.array([0.9, 0.6]),
        Keypoints(rng.normal(size=(5, 3)).astype(np.float32), np.ones((5, 4), np.float32), "e"),
    )
    coop_kp = Keypoints(
        rng.normal(size=(7, 3)).astype(np.float32), np.full((7, 4), 2, np.float32), "coop"
    )
    coop = StageTwoShare(np.array([_box(1.0, 1.0, 0.2)]), np.array([0.8]), coop_kp)
    seen: list[Keypoints] = []

    def refine(boxes: np.ndarray, scores: np.ndarray, kp: Keypoints) -> RefinedBoxes:
        seen.append(kp)
        return RefinedBoxes(boxes + 0.5, scores * 0.5, np.ones(len(boxes), np.bool_))

    shares = [(own, np.eye(4)), (coop, t_coop)]
    out = fuse_boxes(shares, "ego", refine, channels=4)
    ref = late_fusion([own.boxes, coop.boxes], [own.scores, coop.scores], [np.eye(4), t_coop])
    np.testing.assert_array_equal(out.stage_one_boxes, ref.boxes)
    np.testing.assert_array_equal(out.boxes, ref.boxes + 0.5)
    assert out.keypoints_used == 12 and out.refined == len(ref.boxes)
    # the coop's keypoints reach the refiner moved into the ego frame, point by point
    moved = np.array([t_coop[:3, :3] @ p + t_coop[:3, 3] for p in coop_kp.xyz.astype(float)])
    np.testing.assert_allclose(seen[0].xyz[5:], moved, atol=1e-5)
    assert seen[0].frame_id == "ego"
    # keypoints of another width are left out and named; no refiner keeps stage one
    narrow = StageTwoShare(coop.boxes, coop.scores, Keypoints(coop_kp.xyz, np.ones((7, 2)), "c"))
    left = fuse_boxes([(own, np.eye(4)), (narrow, t_coop)], "ego", refine, channels=4)
    assert left.keypoints_used == 5 and "2 features, need 4" in left.problems[0]
    plain = fuse_boxes(shares, "ego", None)
    np.testing.assert_array_equal(plain.boxes, ref.boxes)
    assert plain.keypoints_used == 0 and plain.refined == 0


def test_pose_book_gives_the_frame_its_pose_or_none() -> None:
    from gevbev_core.cooperative.poses import PoseBook

    book = PoseBook(keep=3, tolerance_ns=45)
    for k in range(5):
        book.add(100 * k, rigid(10.0 * k, 0.0, 0.0))
    found = book.at(300)
    assert found is not None and found[1] and np.allclose(found[0], rigid(30.0, 0.0, 0.0))
    near = book.at(440)
    assert near is not None and not near[1] and np.allclose(near[0], rigid(40.0, 0.0, 0.0))
    assert book.at(100) is None  # forgotten (keep=3), and nothing within 45 ns
    assert book.at(350) is None
    with pytest.raises(ValueError, match="rigid"):
        book.add(500, np.full((4, 4), np.nan))


def test_fuse_boxes_drops_the_ego_car_the_others_see() -> None:
    t_coop = rigid(90.0, 10.0, 0.0)  # the coop 10 m ahead, facing left
    ego_car = np.array(_box(0.0, 0.0))
    seen_by_coop = Boxes3D(ego_car[None], "ego").transformed(np.linalg.inv(t_coop), "coop")
    coop = StageTwoShare(
        np.concatenate([seen_by_coop.data, [_box(3.0, 3.0)]]), np.array([0.9, 0.7])
    )
    own = StageTwoShare(np.array([_box(20.0, 5.0)]), np.array([0.8]))
    out = fuse_boxes([(own, np.eye(4)), (coop, t_coop)], "ego", None, ego=ego_car)
    assert len(out.boxes) == 2 and not np.any(np.hypot(*out.boxes[:, :2].T) < 1.0)
    kept = fuse_boxes([(own, np.eye(4)), (coop, t_coop)], "ego", None)
    assert len(kept.boxes) == 3  # without the rule the ego's car is a detection
