"""Rate-adaptive CPM answers: the ego's byte budget per response, learned from how earlier
responses arrived, and the responder's rule for fitting an answer into it.

The ego (BudgetEstimator) asks each CAV for at most `byte_budget` bytes per response: what
its link delivers before the deadline. After each closed request it splits every answer's wait
into the CAV's part (request published -> answer published, the answer's DDS source
timestamp: the request's way to the CAV and the CAV's answer) and the link's (answer
published -> received), and scales the budget so that the link's part fits what the CAVs'
part leaves of a target share of the deadline window (a multiplicative controller, bounded
per step); an incomplete request (an answer missing or late) halves it, and so does one whose
CAVs' part alone filled the target share (counted, `cpu_bound`): a smaller budget is a
shorter answer, since the CAV draws only what its budget can carry (Responder). An answer
that comes after the close still teaches: the budget drops to what would have fit it
(observe_late), so one late request is enough to learn the link. Without source timestamps
(or with one outside [request published, received]: clock skew) the whole wait counts as link
time. Before the first observation the budget is 0 (unlimited) or a cautious share of the
link's nominal rate (for_link).

The CAV (fit_to_budget) answers the most useful requested cells first. Every requested cell
has ego uncertainty >= the request's threshold (a bitmask says no more), so the CAV ranks
them by what it can add: its own certainty 1 - u = S / (2 + S), S = e_fg + e_bg (both layers
together, ties by layer then cell index). Proposals always go (P x 32 bytes); keypoints go only
when every requested cell with evidence fits beside them. What is left out is reported
(Omitted: cells per layer, whether the keypoints were).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from gevbev_core.cooperative.outcome import FusionOutcome
from gevbev_core.cpm.select import (
    CpmRequestData,
    CpmResponseData,
    LayerEvidence,
    Omitted,
    StageTwoShare,
    requested_in_frame,
)
from gevbev_core.data.types import F32, F64, GridSpec
from gevbev_core.errors import ConfigError

__all__ = [
    "BudgetEstimator",
    "certainty",
    "fit_to_budget",
    "narrowed",
    "own_map_candidates",
]

#: Exact wire bytes of a candidate response (the sender's encoder: gevbev_ros.bridge).
SizeOf = Callable[[CpmResponseData], int]


def certainty(layer: LayerEvidence) -> F64:
    """Float64[K]: the sender's certainty 1 - u = S / (2 + S) of each answered cell."""
    s = layer.evidence.astype(np.float64).sum(axis=1)
    out: F64 = s / (2.0 + s)
    return out


def _top_cells(response: CpmResponseData, k: int) -> CpmResponseData:
    """The response with its k most certain cells of both layers (cell order kept)."""
    layers = (response.road, response.object)
    score = np.concatenate([certainty(layer) for layer in layers])
    which = np.concatenate([np.full(len(layer), i) for i, layer in enumerate(layers)])
    index = np.concatenate([np.arange(len(layer)) for layer in layers])
    # most certain first; ties by layer, then cell index (lexsort: last key is primary)
    order = np.lexsort((index, which, -score))[:k]
    kept = []
    for i, layer in enumerate(layers):
        rows = np.sort(index[order][which[order] == i])
        kept.append(LayerEvidence(layer.cells[rows], np.ascontiguousarray(layer.evidence[rows])))
    return replace(response, road=kept[0], object=kept[1])


def fit_to_budget(
    response: CpmResponseData, budget: int, size_of: SizeOf, *, max_tries: int = 8
) -> tuple[CpmResponseData, Omitted]:
    """The response cut to at most `budget` wire bytes (0: unlimited) by the module's rule,
    and what it left out. If even no cells exceed the budget, the response goes without any
    (it still carries the proposals: the ego learns the CAV is there)."""
    if budget <= 0:
        return response, Omitted()
    full = size_of(response)
    if full <= budget:
        return response, Omitted()
    share = response.share
    no_kp = response
    dropped_kp = share is not None and share.keypoints is not None
    if dropped_kp and share is not None:
        no_kp = replace(response, share=StageTwoShare(share.boxes, share.scores, None))
        full = size_of(no_kp)
        if full <= budget:
            return no_kp, Omitted(keypoints=True)
    n = len(no_kp.road) + len(no_kp.object)
    empty = _top_cells(no_kp, 0)
    fixed = size_of(empty)
    k = int(n * max(budget - fixed, 0) / max(full - fixed, 1))
    best = empty
    for _ in range(max_tries):
        if k <= 0:
            break
        candidate = _top_cells(no_kp, k)
        size = size_of(candidate)
        if size <= budget:
            best = candidate
            break
        # shrink by the overshoot (positions cost more per cell in sparser subsets)
        k = min(k - 1, int(k * max(budget - fixed, 0) / max(size - fixed, 1) * 0.98))
    omitted = Omitted(
        len(no_kp.road) - len(best.road), len(no_kp.object) - len(best.object), dropped_kp
    )
    return best, omitted


#: Cells drawn per budget byte at first when narrowing a budgeted answer: COMPACT cells cost at
#: least about 1 byte each (dense answers 1.0-1.1 on the sample bag), so 1.5 overfills the budget.
CELLS_PER_BYTE = 1.5


def own_map_candidates(
    request: CpmRequestData,
    certainty: tuple[F32, F32],
    own_grid: GridSpec,
    t_coop_from_ego: F64,
    u_coop: float,
) -> tuple[tuple[NDArray[np.intp], F32], tuple[NDArray[np.intp], F32]]:
    """Per layer the requested cells that the CAV's own map says it can answer, with that
    evidence: certainty = per layer float32[H*W] of own_grid (its sensor frame), e_fg + e_bg
    at each cell centre, -1 where unobserved; a requested cell counts by the own cell its
    centre falls in (<= 0.28 m away on a 0.4 m grid) and is kept above the answer's bar
    (e_fg + e_bg > 2 / u_coop - 2, as answer_layer). Returns (cells intp[K], evidence
    float32[K]) per layer: the ranking a budgeted answer draws first, before the exact draw."""
    bar = 2.0 / u_coop - 2.0
    out = []
    for (cells, xy), image in zip(
        requested_in_frame(request, t_coop_from_ego), certainty, strict=True
    ):
        own, inside = own_grid.cell_of(xy)
        s = np.where(inside, image[np.maximum(own, 0)], np.float32(-1.0))
        keep = s > bar
        out.append((cells[keep], s[keep].astype(np.float32)))
    return out[0], out[1]


def narrowed(
    request: CpmRequestData,
    candidates: tuple[tuple[NDArray[np.intp], F32], tuple[NDArray[np.intp], F32]],
    k: int,
) -> tuple[CpmRequestData, tuple[int, int]]:
    """The request restricted to the k candidate cells of both layers with the most own-map
    evidence (ties: layer, then cell), and per layer how many candidates it leaves out."""
    (road, s_road), (obj, s_obj) = candidates
    if k <= 0:  # nothing kept: no ranking needed
        none = np.zeros(request.grid.num_cells, np.bool_)
        return replace(request, road_mask=none, object_mask=none.copy()), (len(road), len(obj))
    score = np.concatenate([s_road, s_obj])
    which = np.concatenate([np.zeros(len(road), np.int8), np.ones(len(obj), np.int8)])
    cells = np.concatenate([road, obj])
    top = np.lexsort((cells, which, -score))[: max(k, 0)]
    masks = []
    for i in (0, 1):
        m = np.zeros(request.grid.num_cells, np.bool_)
        m[cells[top][which[top] == i]] = True
        masks.append(m)
    left = (len(road) - int(masks[0].sum()), len(obj) - int(masks[1].sum()))
    return replace(request, road_mask=masks[0], object_mask=masks[1]), left


#: the default share of the deadline window by which the last answer should arrive
TARGET_SHARE = 0.6
#: What the first budget assumes before anything was measured: the CAVs' answers take half of
#: the target share, and the link carries a third of its nominal rate in CPM bytes (DDS
#: headers, fragments, repairs, discovery: bytes on the link were 2-5x the CPM bytes in the
#: link study). Chosen on a validate-seed drive (docs/RESULTS.md, "Radio link").
FIRST_ANSWER_SHARE = 0.5
FIRST_LINK_EFFICIENCY = 1 / 3


def _published_ns(opened_ns: int, sent_ns: int, arrival_ns: int) -> int:
    """When an answer was published: its source stamp, or the request's opening where the stamp
    is unknown (0) or impossible (outside [opened, arrival]: clock skew)."""
    return sent_ns if opened_ns <= sent_ns <= arrival_ns else opened_ns


class BudgetEstimator:
    """The ego's byte budget per response for one request mode; thread-safe.

    target: the share of the deadline window by which the last answer should arrive; step:
    the largest factor one observation may change the budget by (up or down; an incomplete
    request halves it); floor_bytes: the smallest budget; start_bytes: the budget after a first
    incomplete request with nothing to go by; initial_bytes: the first request's budget (0:
    unlimited; for_link gives what a link of known rate carries)."""

    def __init__(
        self,
        *,
        target: float = TARGET_SHARE,
        step: float = 1.5,
        floor_bytes: int = 1024,
        start_bytes: int = 65536,
        initial_bytes: int = 0,
    ) -> None:
        if not 0.0 < target <= 1.0 or step <= 1.0 or floor_bytes < 1 or start_bytes < 1:
            raise ConfigError(
                "BudgetEstimator: needs 0 < target <= 1, step > 1, floor and start bytes >= 1"
            )
        if initial_bytes < 0:
            raise ConfigError("BudgetEstimator: initial_bytes must be >= 0 (0: unlimited)")
        self.target, self.step = target, step
        self.floor_bytes, self.start_bytes = floor_bytes, start_bytes
        self._budget = initial_bytes and max(initial_bytes, floor_bytes)
        self.cpu_bound = 0  # requests whose CAVs' part alone filled the target share
        self._lock = threading.Lock()

    @classmethod
    def for_link(cls, rate_bps: float, deadline_s: float, senders: int) -> BudgetEstimator:
        """An estimator whose first budget is each of `senders` CAVs' share of what a link of
        rate_bps (0: unknown, unlimited) carries in the target share of the deadline that the
        answers leave, at the assumed efficiency (FIRST_ANSWER_SHARE, FIRST_LINK_EFFICIENCY)."""
        if rate_bps <= 0 or deadline_s <= 0:
            return cls()
        window = TARGET_SHARE * (1.0 - FIRST_ANSWER_SHARE) * deadline_s
        share = rate_bps / 8.0 * FIRST_LINK_EFFICIENCY * window / max(senders, 1)
        return cls(initial_bytes=max(int(share), 1))

    def budget(self) -> int:
        """Bytes per response for the next request (0: unlimited, nothing learned yet)."""
        with self._lock:
            return self._budget

    def observe(
        self,
        *,
        opened_ns: int,
        deadline_ns: int,
        arrivals: list[tuple[int, int, int]],
        complete: bool,
    ) -> int:
        """Learn from one closed request: arrivals (sent ns, arrival ns, wire bytes) of the
        decoded answers it held when it closed (fused, or stamped past the deadline; one that
        came after the close is not among them: observe_late takes it), sent 0 when unknown;
        complete: every expected CAV's answer was fused. The new budget."""
        with self._lock:
            window = deadline_ns - opened_ns
            spans = [(_published_ns(opened_ns, s, t), t, b) for s, t, b in arrivals]
            answering = max((s - opened_ns for s, _, _ in spans), default=0)
            sent = max((b for _, _, b in spans), default=0)
            base = self._budget or sent or self.start_bytes
            cpu_bound = bool(spans) and answering >= self.target * window
            self.cpu_bound += cpu_bound
            if cpu_bound or not complete or not spans:
                new = base / 2.0
            else:
                link = max(*(t - s for s, t, _ in spans), 1)
                room = self.target * window - answering
                new = float(np.clip(sent * room / link, base / self.step, base * self.step))
                if sent < base:  # the CAVs had less to say: grow slowly past what they sent
                    new = min(new, max(base, self.step * sent))
            self._budget = max(int(new), self.floor_bytes)
            return self._budget

    def observe_late(
        self, *, opened_ns: int, deadline_ns: int, sent_ns: int, arrival_ns: int, wire_bytes: int
    ) -> int:
        """Learn from an answer that came after its request closed (the close, incomplete,
        halved the budget already): it shows what the link carried in what time, so the
        budget drops to what would have fit it, as observe() sizes a complete request. Only
        down: several late answers of one request each lower it to their fit. Unchanged
        when the CAV's part alone filled the target share (fewer bytes would not have made
        it) or nothing is known of the budget. The new budget."""
        with self._lock:
            window = deadline_ns - opened_ns
            s = _published_ns(opened_ns, sent_ns, arrival_ns)
            room = self.target * window - (s - opened_ns)
            if room <= 0 or wire_bytes <= 0 or not self._budget:
                return self._budget
            fit = wire_bytes * room / max(arrival_ns - s, 1)
            self._budget = max(min(self._budget, int(fit)), self.floor_bytes)
            return self._budget

    def observe_outcome(self, out: FusionOutcome) -> int | None:
        """observe() a fused request (None, unchanged, when it had no deadline)."""
        p = out.pending
        if p.request.deadline_ns is None:
            return None
        stats = out.result.stats
        complete = not stats.missing and stats.late == 0 and out.invalid == 0
        return self.observe(
            opened_ns=p.opened_ns,
            deadline_ns=p.request.deadline_ns,
            arrivals=[
                (a.sent_ns, a.arrival_ns, a.wire.total)
                for a in p.arrivals
                if a.response is not None
            ],
            complete=complete,
        )
