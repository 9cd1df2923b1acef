"""The ego's session: a request per mode, answers admitted until complete or due, fusion and
the byte budget learned from how the answers came."""

from __future__ import annotations

import numpy as np
import pytest

from gevbev_core.cooperative import (
    Admission,
    Admitted,
    Arrival,
    BoxFusion,
    EgoSession,
    Responder,
    WireSize,
    fuse_boxes,
)
from gevbev_core.cpm.select import StageTwoShare
from gevbev_core.errors import ConfigError
from gevbev_core.trust import Reason
from tests.gevbev_core.cooperative.test_cooperative import _frame, view

MS = 1_000_000


def test_session_plans_admits_fuses_and_learns_the_budget() -> None:
    session = EgoSession(
        "ego", ["ego", "a", "b"], ["cpm_all", "share_all"], u_ego=0.5, deadline_ms=100.0,
        stage_two=True, adaptive_budget=True, link_rate_mbit=6.0,
    )  # fmt: skip
    assert session.expected == ["a", "b"] and session.primary == "cpm_all"
    planned = session.plan(view(np.random.default_rng(3)), now_ns=0)
    (m1, cpm_all), (m2, share_all) = planned
    assert (m1.value, m2.value) == ("cpm_all", "share_all")
    assert cpm_all is not None and share_all is not None
    assert cpm_all.stage_two and not share_all.stage_two  # stage two: the primary mode only
    # each CAV's share of what a third of 6 Mbit/s carries in half of 60 % of 100 ms
    assert cpm_all.byte_budget == share_all.byte_budget == 3_750
    frame = _frame(cpm_all.stamp_ns)

    def arrival(cav: str, sent_ms: float, at_ms: float) -> Arrival:
        response = Responder(cav).answer(cpm_all, frame)
        return Arrival(
            cav, int(at_ms * MS), response, WireSize(total=9_000), "", int(sent_ms * MS)
        )

    assert session.request(cpm_all.seq) is cpm_all
    first = session.admit(cpm_all.seq, arrival("a", 5, 10))
    assert first == Admitted(Admission.ADDED) and first.verdict(10 * MS) is None
    got = session.admit(cpm_all.seq, arrival("b", 5, 30))
    done = got.done
    assert got.admission is Admission.COMPLETE and done is not None and got.verdict(0) is None
    assert session.request(cpm_all.seq) is None  # closed
    out, cpu_bound = session.close(done, 30 * MS)
    assert out.result.stats.used == 2 and not cpu_bound
    # the boxes: the answers carry no share here, so the ego's own alone, or none at all
    boxes = BoxFusion("ego")
    assert boxes.of(out, None) is None
    own = StageTwoShare(np.array([[4.0, 1.0, 0.0, 4.0, 2.0, 1.5, 0.3]]), np.array([0.7]))
    fused = boxes.of(out, own)
    assert fused is not None
    want = fuse_boxes([(own, np.eye(4))], "ego")
    np.testing.assert_array_equal(fused.boxes, want.boxes)
    np.testing.assert_array_equal(fused.scores, [0.7])
    # 9 KB took the link 25 ms after 5 ms of answering: 9 KB x (60 - 5) / 25 ms would fit,
    # the step bounds the growth to 1.5x
    assert session.budgets["cpm_all"].budget() == 5_625
    # share_all was never answered: due at its deadline, fused with nothing, its budget halved
    assert session.due(99 * MS) == []
    assert session.next_deadline_ns() == 100 * MS
    (late,) = session.due(100 * MS)
    assert session.next_deadline_ns() is None
    out, cpu_bound = session.close(late, 100 * MS)
    assert sorted(out.result.stats.missing) == ["a", "b"] and not cpu_bound
    assert session.budgets["share_all"].budget() == 1_875
    # an answer after the close is late, and still teaches: 9 KB took 395 ms after 5 ms of
    # answering, so what fits is 9 KB x (60 - 5) / 395 ms, below the halved budget
    late_answer = session.admit(share_all.seq, arrival("a", 5, 400))
    assert late_answer == Admitted(Admission.LATE, closed_ns=100 * MS)
    assert late_answer.verdict(400 * MS) == ("responses_late", "300 ms after its request")
    assert session.budgets["share_all"].budget() == 1_253
    assert session.budgets["cpm_all"].budget() == 5_625  # the other mode's: its own
    # live parameters reach the next request
    session.set_u_ego(0.9)
    session.set_deadline_ms(40.0)
    again = session.plan(view(np.random.default_rng(3)), now_ns=200 * MS)[0][1]
    assert again is not None and again.u_threshold == 0.9 and again.deadline_ns == 240 * MS


def test_session_refuses_what_the_check_refuses_and_names_strays() -> None:
    session = EgoSession("ego", ["a", "b"], ["cpm_all"], u_ego=0.5, deadline_ms=100.0,
                         stage_two=False)  # fmt: skip
    ((_, request),) = session.plan(view(np.random.default_rng(3)), now_ns=0)
    assert request is not None
    response = Responder("a").answer(request, _frame(request.stamp_ns))
    seen: list[tuple[object, object]] = []

    def check(resp: object, req: object) -> Reason | None:
        seen.append((resp, req))
        return Reason.OUT_OF_RANGE

    refused = session.admit(request.seq, Arrival("a", 10 * MS, response), check)
    assert seen == [(response, request)]
    assert refused == Admitted(None, refused=Reason.OUT_OF_RANGE.value)
    assert refused.verdict(10 * MS) == (
        f"rejected_{Reason.OUT_OF_RANGE.value}",
        Reason.OUT_OF_RANGE.value,
    )
    # refused: not in the table, the request still waits for both
    assert session.admit(request.seq, Arrival("a", 20 * MS, response)).admission is (
        Admission.ADDED
    )
    # an answer that decoded to nothing is not checked; a stray one is unmatched
    assert session.admit(request.seq, Arrival("b", 30 * MS, None), check).done is not None
    assert len(seen) == 1
    stray = session.admit(request.seq + 99, Arrival("b", 40 * MS, response), check)
    assert stray.admission is Admission.UNKNOWN and len(seen) == 1
    assert stray.verdict(40 * MS) == ("responses_unmatched", "without its request")


def test_session_without_budgets_and_bad_modes() -> None:
    session = EgoSession("ego", ["a"], ["cpm_road"], u_ego=0.5, deadline_ms=50.0, stage_two=False)
    ((mode, request),) = session.plan(view(np.random.default_rng(1), road_cells=False), 0)
    assert mode.value == "cpm_road" and request is None  # no HD map: nothing to ask
    assert session.budgets == {}
    with pytest.raises(ConfigError, match="modes must be among"):
        EgoSession("ego", ["a"], ["cpm_everything"], u_ego=0.5, deadline_ms=50.0, stage_two=False)
    with pytest.raises(ConfigError, match="modes must be among"):
        EgoSession("ego", ["a"], [], u_ego=0.5, deadline_ms=50.0, stage_two=False)
