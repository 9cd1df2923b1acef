"""The responder: a cooperative CAV's answers to CPM requests from its recent frames."""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from enum import Enum
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from gevbev_core.cooperative.budget import (
    CELLS_PER_BYTE,
    fit_to_budget,
    narrowed,
    own_map_candidates,
)
from gevbev_core.cpm.select import (
    CpmRequestData,
    CpmResponseData,
    EvidenceSource,
    Omitted,
    StageTwoShare,
    make_response,
)
from gevbev_core.data.types import F32, F64, GridSpec
from gevbev_core.errors import ConfigError
from gevbev_core.evidential.field import EvidenceField

if TYPE_CHECKING:
    from gevbev_core.model.gevbev import Prediction
    from gevbev_core.model.heads.keypoints import Keypoints

__all__ = ["Answer", "AnswerKind", "FrameEvidence", "Responder"]


@dataclass(frozen=True)
class FrameEvidence:
    """What a CAV answers from, for one LiDAR frame: its road and object evidence (sensor
    frame; None for a model without evidence, which cannot answer), its pose
    t_map_from_sensor float64[4, 4], its stage-two share (proposals, keypoints) and the grid
    of its own map (own_grid, sensor frame; None: unknown), on which a budgeted answer ranks
    the requested cells before drawing the best of them (own_certainty); own_rasters: the
    road and object fields rasterized on own_grid (rasterize_shared), when the caller made
    them already (for its map message), so that ranking costs no second rasterization."""

    stamp_ns: int
    t_map_from_sensor: F64
    road: EvidenceSource | None
    object: EvidenceSource | None
    share: StageTwoShare | None = None
    own_grid: GridSpec | None = None
    own_rasters: Sequence[tuple[NDArray[np.uint32], F32]] | None = None

    @cached_property
    def own_certainty(self) -> tuple[F32, F32] | None:
        """Per layer float32[H*W] of own_grid: e_fg + e_bg at each cell centre, -1 where
        unobserved (None without own_grid or evidence fields). Computed once per frame."""
        road, obj, grid = self.road, self.object, self.own_grid
        if grid is None or not (
            isinstance(road, EvidenceField) and isinstance(obj, EvidenceField)
        ):
            return None
        from gevbev_core.evidential.field import rasterize_shared

        rasters = self.own_rasters
        if rasters is None:
            rasters = rasterize_shared([road, obj], grid)
        out = []
        for idx, ev in rasters:
            image = np.full(grid.num_cells, -1.0, np.float32)
            image[idx] = ev.sum(axis=1)
            out.append(image)
        return out[0], out[1]

    @staticmethod
    def of_prediction(
        stamp_ns: int,
        t_map_from_sensor: F64,
        prediction: Prediction,
        keypoints: Keypoints | None,
        own_grid: GridSpec | None = None,
        *,
        own_rasters: Sequence[tuple[NDArray[np.uint32], F32]] | None = None,
    ) -> FrameEvidence:
        """A frame's evidence from the model's Prediction: its evidence fields prepared for
        queries now (their search structures, before a request needs them; a softmax field,
        the bev ablation's, cannot answer: None), its proposals and `keypoints` as the
        stage-two share (None: not shared), the grid of its own map and, if made, both
        fields rasterized on it."""
        road, obj = prediction.road, prediction.object
        fields = [f if isinstance(f, EvidenceField) else None for f in (road, obj)]
        for f in fields:
            if f is not None:
                f.prepare()
        d = prediction.detections
        return FrameEvidence(
            stamp_ns, t_map_from_sensor, fields[0], fields[1],
            StageTwoShare(d.boxes, d.scores, keypoints), own_grid, own_rasters,
        )  # fmt: skip


class AnswerKind(Enum):
    """What became of a request."""

    ANSWERED = "answered"  # from the frame of the request's stamp
    OLDER_FRAME = (
        "answered_with_older_frame"  # that frame is gone or never came: the newest before
    )
    TOO_OLD = "requests_too_old"  # every frame we keep is newer than the request
    OWN = "own_request"  # we are the requesting ego
    NOT_FOR_ME = "requests_not_for_me"  # recipients name other CAVs
    NO_EVIDENCE = "no_evidence_variant"  # the model has no evidence fields to share
    DROPPED = "requests_dropped"  # the waiting queue was full: the oldest waiting one


@dataclass(frozen=True)
class Answer:
    """A request's fate: the response to publish (None unless answered), how long it waited
    for its frame (s) and how long the answer took (s)."""

    request: CpmRequestData
    kind: AnswerKind
    response: CpmResponseData | None = None
    waited_s: float = 0.0
    answer_s: float = 0.0


@dataclass
class AnswerTimes:
    """What a responder's published answers took and weighed: per answer the whole (request
    received -> response published) and each stage (queued for its frame, make_response,
    message, publish) in ms, and (ego id, request seq, bytes)."""

    total_ms: list[float] = field(default_factory=list)
    stages_ms: dict[str, list[float]] = field(default_factory=dict)
    published: list[tuple[str, int, int]] = field(default_factory=list)

    def record(self, answer: Answer, message_s: float, publish_s: float, size: int) -> None:
        stages = {
            "queued": answer.waited_s, "make_response": answer.answer_s,
            "message": message_s, "publish": publish_s,
        }  # fmt: skip
        for stage, seconds in stages.items():
            self.stages_ms.setdefault(stage, []).append(1000 * seconds)
        self.total_ms.append(1000 * sum(stages.values()))
        self.published.append((answer.request.ego_id, answer.request.seq, size))


class Responder:
    """Answers requests from the last keep_frames frames; a request for a frame that has not
    been processed yet waits until it is (add_frame answers it then). Thread-safe: frames
    come from the inference thread, requests from the executor.

    u_coop: answer requested cells where the CAV's uncertainty is below it (paper: 1.0, any
    evidence); may change between requests (live parameter). size_of(request, response): the
    exact wire bytes of a response (the sender's encoder); with it, a request's byte budget is
    honoured (fit_to_budget: most certain cells first), without it the budget is ignored.
    """

    def __init__(
        self,
        sender_id: str,
        *,
        u_coop: float = 1.0,
        keep_frames: int = 10,
        max_waiting: int = 64,
        clock: Callable[[], float] = time.monotonic,
        size_of: Callable[[CpmRequestData, CpmResponseData], int] | None = None,
    ) -> None:
        if not sender_id:
            raise ConfigError("Responder: sender_id is required")
        if keep_frames < 1 or max_waiting < 1:
            raise ConfigError("Responder: keep_frames and max_waiting must be >= 1")
        self.sender_id = sender_id
        self.u_coop = float(u_coop)
        self.keep_frames = keep_frames
        self.max_waiting = max_waiting
        self.clock = clock
        self.size_of = size_of
        self.validate()
        self._frames: OrderedDict[int, FrameEvidence] = OrderedDict()
        self._waiting: list[tuple[CpmRequestData, float]] = []
        self._budgets_seen = False
        self._lock = threading.Lock()

    def validate(self) -> None:
        if not 0.0 < self.u_coop <= 1.0:
            raise ConfigError(f"Responder: u_coop {self.u_coop} not in (0, 1]")

    def answer(self, request: CpmRequestData, frame: FrameEvidence) -> CpmResponseData | None:
        """The response to `request` from `frame` (None: the frame has no evidence). The share
        carries the keypoints only when the request asks for stage two."""
        if frame.road is None or frame.object is None:
            return None
        share = frame.share
        if share is not None and not request.stage_two and share.keypoints is not None:
            share = StageTwoShare(share.boxes, share.scores, None, share.problems)
        size_of = self.size_of
        if request.byte_budget <= 0 or size_of is None:
            return self._draw(request, frame, share)
        budgeted = self._budgeted(request, frame, share, size_of)
        if budgeted is not None:
            return budgeted
        fitted, omitted = fit_to_budget(
            self._draw(request, frame, share),
            request.byte_budget,
            lambda r: size_of(request, r),
        )
        return replace(fitted, omitted=omitted)

    def _draw(
        self, request: CpmRequestData, frame: FrameEvidence, share: StageTwoShare | None
    ) -> CpmResponseData:
        """make_response: the frame's fields drawn at every cell `request` asks for."""
        assert frame.road is not None and frame.object is not None
        return make_response(
            request, frame.road, frame.object, frame.t_map_from_sensor, self.u_coop,
            sender_id=self.sender_id, stamp_ns=frame.stamp_ns, share=share,
        )  # fmt: skip

    def _budgeted(
        self,
        request: CpmRequestData,
        frame: FrameEvidence,
        share: StageTwoShare | None,
        size_of: Callable[[CpmRequestData, CpmResponseData], int],
    ) -> CpmResponseData | None:
        """A budgeted answer drawing only the most promising requested cells: ranked by the
        frame's own map (own_map_candidates), the best CELLS_PER_BYTE x what the share leaves
        of the budget are drawn exactly and fitted (fit_to_budget: most certain first); while
        that fits without a cut, twice as many; none when the share alone fills the budget.
        The candidates never drawn count as omitted. None: no own map to rank on, or the
        budget may hold every candidate: the caller draws every requested cell (the ranking
        misses cells at the edge of the own map's coverage)."""
        self._budgets_seen = True
        certainty, grid = frame.own_certainty, frame.own_grid
        if certainty is None or grid is None:
            return None
        t_coop_from_ego = np.linalg.inv(frame.t_map_from_sensor) @ request.t_map_from_ego
        candidates = own_map_candidates(request, certainty, grid, t_coop_from_ego, self.u_coop)
        total = sum(len(c) for c, _ in candidates)
        # the share without its keypoints (they go only when every cell fits beside them)
        # may fill the budget alone (the proposals of a busy scene): then not one cell is
        # drawn, and the answer is what drawing and cutting would have left
        bare, left = narrowed(request, candidates, 0)
        response = self._draw(bare, frame, share)
        no_kp = response
        if response.share is not None and response.share.keypoints is not None:
            no_kp = replace(response, share=replace(response.share, keypoints=None))
        fixed = size_of(request, no_kp)
        if fixed >= request.byte_budget:
            cut = Omitted(left[0], left[1], keypoints=no_kp is not response)
            return replace(no_kp, omitted=cut)
        k = max(1, int(CELLS_PER_BYTE * (request.byte_budget - fixed)))
        while k < total:
            sub, left = narrowed(request, candidates, k)
            fitted, omitted = fit_to_budget(
                self._draw(sub, frame, share),
                request.byte_budget,
                lambda r: size_of(request, r),
            )
            if omitted.road + omitted.object > 0:  # the budget is full
                cut = replace(
                    omitted, road=omitted.road + left[0], object=omitted.object + left[1]
                )
                return replace(fitted, omitted=cut)
            k *= 2
        return None

    def submit(self, request: CpmRequestData) -> list[Answer]:
        """A request arrived: its answer now, or [] while its frame is still coming (and the
        oldest waiting request when the queue overflows)."""
        if request.ego_id == self.sender_id:
            return [Answer(request, AnswerKind.OWN)]
        if not request.asks(self.sender_id):
            return [Answer(request, AnswerKind.NOT_FOR_ME)]
        with self._lock:
            self._waiting.append((request, self.clock()))
            dropped = []
            while len(self._waiting) > self.max_waiting:
                dropped.append(Answer(self._waiting.pop(0)[0], AnswerKind.DROPPED))
        return dropped + self._serve()

    def add_frame(self, frame: FrameEvidence) -> list[Answer]:
        """A frame was processed: keep it, answer the requests waiting for it. Its own-map
        ranking is made now (the caller's thread), not on the answer path, once budgeted
        requests came or whenever the frame brings its rasters (then it costs ~1 ms)."""
        if self._budgets_seen or frame.own_rasters is not None:
            _ = frame.own_certainty
        with self._lock:
            self._frames[frame.stamp_ns] = frame
            self._frames.move_to_end(frame.stamp_ns)
            while len(self._frames) > self.keep_frames:
                self._frames.popitem(last=False)
        return self._serve()

    def frame(self, stamp_ns: int) -> FrameEvidence | None:
        with self._lock:
            return self._frames.get(stamp_ns)

    def _serve(self) -> list[Answer]:
        """Answer every waiting request whose frame we have (or have passed)."""
        with self._lock:
            frames = dict(self._frames)
            newest = max(frames) if frames else None
            ready, keep = [], []
            for request, since in self._waiting:
                if request.stamp_ns not in frames and (
                    newest is None or newest < request.stamp_ns
                ):
                    keep.append((request, since))
                else:
                    ready.append((request, since))
            self._waiting = keep
        out = []
        for request, since in ready:
            frame = frames.get(request.stamp_ns)
            kind = AnswerKind.ANSWERED
            if frame is None:
                older = [s for s in frames if s <= request.stamp_ns]
                if not older:
                    out.append(Answer(request, AnswerKind.TOO_OLD))
                    continue
                frame, kind = frames[max(older)], AnswerKind.OLDER_FRAME
            start = self.clock()
            response = self.answer(request, frame)
            if response is None:
                out.append(Answer(request, AnswerKind.NO_EVIDENCE))
                continue
            out.append(Answer(request, kind, response, start - since, self.clock() - start))
        return out
