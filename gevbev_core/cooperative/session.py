"""The ego's side of the CPM exchange, for every request mode it runs: plan a request per ego
map (RequestPlanner), keep it open until every expected CAV answered or its deadline passed
(PendingTable), fuse what came (fuse_pending) and learn the byte budget from how it came
(BudgetEstimator, with rate-adaptive answers). The ego_node wires it to topics."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import Enum

from gevbev_core.cooperative.budget import BudgetEstimator
from gevbev_core.cooperative.outcome import FusionOutcome, fuse_pending
from gevbev_core.cooperative.pending import Admission, Arrival, Pending, PendingTable
from gevbev_core.cooperative.planner import EgoView, RequestMode, RequestPlanner
from gevbev_core.cpm.select import CpmRequestData, CpmResponseData
from gevbev_core.errors import ConfigError

__all__ = ["Admitted", "EgoSession"]

#: a plausibility check of a decoded answer against its request: why it is refused, or None
Check = Callable[[CpmResponseData, CpmRequestData], Enum | None]


@dataclass(frozen=True)
class Admitted:
    """What EgoSession.admit did with an answer: the table's admission (None: refused by the
    check, `refused` names why), the request to fuse now when the answer completed it, and
    when the answer's request had closed (ns; LATE only)."""

    admission: Admission | None
    done: Pending | None = None
    refused: str | None = None
    closed_ns: int | None = None

    def verdict(self, arrival_ns: int) -> tuple[str, str] | None:
        """(counter, why) for an answer that is not kept, arrived at arrival_ns: refused,
        late ("12 ms after its request") or unmatched; None when kept."""
        if self.refused is not None:
            return f"rejected_{self.refused}", self.refused
        if self.admission is Admission.LATE and self.closed_ns is not None:
            after = (arrival_ns - self.closed_ns) / 1e6
            return "responses_late", f"{after:.0f} ms after its request"
        if self.admission in (Admission.LATE, Admission.UNKNOWN):
            return "responses_unmatched", "without its request"
        return None


class EgoSession:
    """Requests of ego `ego_id` to `cavs` (the ego itself is not expected to answer) in
    `modes` (the first is the primary: its answers carry the stage-two share when
    stage_two); u_ego and deadline_ms as RequestPlanner's (both may change between frames);
    adaptive_budget: each request carries a learned byte budget, the first from the radio's
    nominal link_rate_mbit (0: unknown, unlimited). plan() runs on the executor, close() on
    the fusion worker: the table and the estimators are thread-safe."""

    def __init__(
        self,
        ego_id: str,
        cavs: Sequence[str],
        modes: Sequence[str],
        *,
        u_ego: float,
        deadline_ms: float,
        stage_two: bool,
        adaptive_budget: bool = False,
        link_rate_mbit: float = 0.0,
    ) -> None:
        known = [m.value for m in RequestMode]
        if not modes or any(m not in known for m in modes):
            raise ConfigError(f"ego session: modes must be among {known}, got {list(modes)}")
        self.modes = [RequestMode(m) for m in modes]
        self.expected = [c for c in cavs if c and c != ego_id]
        self.planner = RequestPlanner(
            ego_id,
            u_ego=u_ego,
            deadline_ns=int(deadline_ms * 1e6),
            stage_two_mode=self.modes[0] if stage_two else None,
        )
        self.table = PendingTable(self.expected)
        rate, window = link_rate_mbit * 1e6, deadline_ms / 1000
        self.budgets = {
            m.value: BudgetEstimator.for_link(rate, window, len(self.expected))
            for m in self.modes
            if adaptive_budget
        }

    @property
    def primary(self) -> str:
        """The mode whose fused map is the ego's output."""
        return self.modes[0].value

    def set_u_ego(self, value: float) -> None:
        self.planner.u_ego = value

    def set_deadline_ms(self, value: float) -> None:
        self.planner.deadline_ns = int(value * 1e6)

    def plan(self, view: EgoView, now_ns: int) -> list[tuple[RequestMode, CpmRequestData | None]]:
        """One request per mode for the ego's map `view`, opened at now_ns (None: the mode
        cannot be asked, CPM_road without the HD map)."""
        out: list[tuple[RequestMode, CpmRequestData | None]] = []
        for mode in self.modes:
            budget = self.budgets[mode.value].budget() if self.budgets else 0
            request = self.planner.plan(view, mode, now_ns=now_ns, byte_budget=budget)
            if request is not None:
                self.table.open(Pending(mode.value, request, view, now_ns))
            out.append((mode, request))
        return out

    def request(self, seq: int) -> CpmRequestData | None:
        """The open request `seq` (what its answers are decoded against), or None."""
        return self.table.request(seq)

    def admit(self, seq: int, arrival: Arrival, check: Check | None = None) -> Admitted:
        """An answer to request `seq` arrived: refused when `check` finds its decoded response
        implausible for the open request, else PendingTable.add (the pending request to fuse
        once every expected CAV answered). A late one still teaches its mode's byte budget
        (BudgetEstimator.observe_late)."""
        request = self.table.request(seq)
        if check is not None and arrival.response is not None and request is not None:
            reason = check(arrival.response, request)
            if reason is not None:
                return Admitted(None, refused=str(reason.value))
        admission, done = self.table.add(seq, arrival)
        closed = self.table.closed(seq) if admission is Admission.LATE else None
        budget = self.budgets.get(closed.mode) if closed is not None else None
        if closed is not None and budget is not None and closed.deadline_ns is not None:
            budget.observe_late(
                opened_ns=closed.opened_ns,
                deadline_ns=closed.deadline_ns,
                sent_ns=arrival.sent_ns,
                arrival_ns=arrival.arrival_ns,
                wire_bytes=arrival.wire.total,
            )
        return Admitted(admission, done, closed_ns=None if closed is None else closed.at_ns)

    def due(self, now_ns: int) -> list[Pending]:
        """The open requests whose deadline passed, closed now."""
        return self.table.due(now_ns)

    def next_deadline_ns(self) -> int | None:
        """When the next open request is due (ns; None: none is open with a deadline)."""
        return self.table.next_deadline_ns()

    def close(self, pending: Pending, closed_ns: int) -> tuple[FusionOutcome, bool]:
        """Fuse a closed request; with adaptive budgets, learn from it. The outcome, and
        whether the CAVs' own part of the wait alone filled the budget's target share."""
        out = fuse_pending(pending, closed_ns, expected=self.expected)
        budget = self.budgets.get(pending.mode)
        if budget is None:
            return out, False
        before = budget.cpu_bound
        budget.observe_outcome(out)
        return out, budget.cpu_bound > before
