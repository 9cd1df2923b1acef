"""The fusion outcome of one request: fused evidence, late-fused and refined boxes, its stats."""

from __future__ import annotations

from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from gevbev_core.cooperative.pending import Arrival, Pending
from gevbev_core.cpm.fusion import FusionResult, fuse
from gevbev_core.cpm.select import StageTwoShare
from gevbev_core.data.types import F64

if TYPE_CHECKING:
    from gevbev_core.model.heads.keypoints import Keypoints
    from gevbev_core.model.heads.roi import RefinedBoxes

__all__ = ["BoxFusion", "FusedBoxes", "FusionOutcome", "Refiner", "fuse_boxes", "fuse_pending"]

#: Stage two: (fused boxes float64[K, 7], scores float64[K], keypoints in their frame) ->
#: refined boxes (RoiHead.refine).
Refiner = Callable[[F64, F64, "Keypoints"], "RefinedBoxes"]


@dataclass(frozen=True)
class FusedBoxes:
    """Late-fused boxes of several CAVs in one frame: boxes float64[K, 7] and scores
    float64[K] after stage two (the stage-one ones when nothing refined them), stage_one_*
    the late fusion's own output; keypoints_used: keypoints the refinement read; refined:
    boxes it changed; problems: shares left out of the refinement, one line each."""

    boxes: F64
    scores: F64
    stage_one_boxes: F64
    stage_one_scores: F64
    keypoints_used: int = 0
    refined: int = 0
    problems: tuple[str, ...] = ()


def fuse_boxes(
    shares: Sequence[tuple[StageTwoShare, F64]],
    frame_id: str,
    refine: Refiner | None = None,
    *,
    channels: int | None = None,
    ego: F64 | None = None,
) -> FusedBoxes:
    """Late fusion of the CAVs' proposals in the ego frame `frame_id`, then stage two.

    shares: per CAV its share (sender frame) and T_ego_from_sender float64[4, 4] (identity
    for the ego). The proposals are fused by rotated BEV NMS across CAVs (late_fusion); with
    a refiner, the fused boxes are refined with the keypoints of every share that has them,
    moved into the ego frame (channels: the width the refiner needs; other shares are left
    out and named in problems). Without keypoints the stage-one boxes stay. ego float[7]: the
    ego's own car (ego frame), dropped from every share's boxes as received, from the fused
    and from the refined boxes (gevbev_core.boxes.ego).
    """
    from gevbev_core.boxes.ego import drop_ego, drop_ego_per_cav  # loads torch, as does:
    from gevbev_core.model.heads.det import late_fusion
    from gevbev_core.model.heads.keypoints import Keypoints

    boxes = [s.boxes for s, _ in shares]
    scores = [s.scores for s, _ in shares]
    transforms = [t for _, t in shares]
    if ego is not None:
        boxes, scores = drop_ego_per_cav(boxes, scores, transforms, ego)
    fused = late_fusion(boxes, scores, transforms)
    s1_boxes, s1_scores = fused.boxes, fused.scores
    if ego is not None:
        s1_boxes, s1_scores = drop_ego(s1_boxes, s1_scores, ego)
    problems: list[str] = []
    parts = []
    for i, (share, t) in enumerate(shares):
        kp = share.keypoints
        if refine is None or kp is None:
            continue
        if channels is not None and kp.channels != channels:
            problems.append(f"share {i}: keypoints have {kp.channels} features, need {channels}")
            continue
        parts.append(kp.transformed(t, frame_id))
    if refine is None or not parts:
        return FusedBoxes(s1_boxes, s1_scores, s1_boxes, s1_scores, problems=tuple(problems))
    kp = Keypoints.concat(parts, frame_id, parts[0].channels)
    refined = refine(s1_boxes, s1_scores, kp)
    out_boxes, out_scores = refined.boxes, refined.scores
    if ego is not None:
        out_boxes, out_scores = drop_ego(out_boxes, out_scores, ego)
    return FusedBoxes(
        out_boxes,
        out_scores,
        s1_boxes,
        s1_scores,
        keypoints_used=len(kp),
        refined=int(np.sum(refined.refined)),
        problems=tuple(problems),
    )


@dataclass(frozen=True)
class FusionOutcome:
    """A closed request fused: the pending request, the fused layers with their stats
    (FusionResult), the arrivals whose evidence was fused (used, in order) and those that
    could not be decoded; closed_ns: when it was closed (the table's clock)."""

    pending: Pending
    result: FusionResult
    used: tuple[Arrival, ...]
    undecodable: tuple[Arrival, ...]
    closed_ns: int

    @property
    def invalid(self) -> int:
        """Responses not fused because they were broken (undecodable or not fitting)."""
        return len(self.undecodable) + self.result.stats.invalid

    @property
    def problems(self) -> tuple[str, ...]:
        """One line per response, or part of one, that was dropped, for the log."""
        lines = [f"response from {a.sender_id!r}: {a.problem}" for a in self.undecodable]
        lines += self.result.stats.problems
        for a in self.used:
            share = a.response.share if a.response is not None else None
            lines += [f"share of {a.sender_id!r}: {p}" for p in (share.problems if share else ())]
        return tuple(lines)

    def counts(self) -> dict[str, int]:
        """What the ego counts of this fusion: responses late, invalid, fused and missing, and
        per unreadable share part bad_<part> (bad_share_parts)."""
        stats = self.result.stats
        return {
            "responses_late": stats.late,
            "responses_invalid": self.invalid,
            "responses_fused": stats.used,
            "responses_missing": len(stats.missing),
            **{f"bad_{part}": n for part, n in self.bad_share_parts().items()},
        }

    def bad_share_parts(self) -> dict[str, int]:
        """{part: count} of the fused responses' share parts that could not be read
        ("proposals", "keypoints": StageTwoShare.problems say "<part>: <why>")."""
        counts: dict[str, int] = {}
        for a in self.used:
            share = a.response.share if a.response is not None else None
            for p in share.problems if share else ():
                part = p.split(":", 1)[0]
                counts[part] = counts.get(part, 0) + 1
        return counts

    def box_shares(self, own: StageTwoShare | None) -> list[tuple[StageTwoShare, F64]]:
        """(share, T_ego_from_sender) of the ego's own share (first, identity) and of every
        fused response that carries one: fuse_boxes' input."""
        t_ego_inv = np.linalg.inv(self.pending.request.t_map_from_ego)
        shares = [(own, np.eye(4))] if own is not None else []
        for a in self.used:
            r = a.response
            if r is not None and r.share is not None:
                shares.append((r.share, t_ego_inv @ r.t_map_from_sender))
        return shares


@dataclass(frozen=True)
class BoxFusion:
    """The ego's late box fusion (fuse_boxes): its frame, stage two's refiner (None: the
    stage-one boxes) with the keypoint width it reads, its own car float64[7] (ego frame) to
    drop."""

    frame_id: str
    refine: Refiner | None = None
    channels: int | None = None
    ego: F64 | None = None

    def of(self, out: FusionOutcome, own: StageTwoShare | None) -> FusedBoxes | None:
        """The boxes of closed request `out` from the ego's own share (None: none came) and
        the fused answers' shares; None when there is no share at all."""
        shares = out.box_shares(own)
        if not shares:
            return None
        return fuse_boxes(shares, self.frame_id, self.refine, channels=self.channels, ego=self.ego)


def fuse_pending(
    pending: Pending, closed_ns: int, *, expected: Collection[str] = ()
) -> FusionOutcome:
    """Fuse a closed request: the ego's evidence plus every decodable answer that fits the
    request and arrived by its deadline (fuse); the rest is counted."""
    good = [a for a in pending.arrivals if a.response is not None]
    bad = tuple(a for a in pending.arrivals if a.response is None)
    result = fuse(
        pending.request,
        pending.ego.road,
        pending.ego.object,
        [a.response for a in good if a.response is not None],
        arrival_ns=[a.arrival_ns for a in good],
        expected_senders=expected,
    )
    used = tuple(good[i] for i in result.stats.used_index)
    return FusionOutcome(pending, result, used, bad, closed_ns)
