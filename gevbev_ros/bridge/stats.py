"""gevbev_core FusionOutcome -> gevbev_msgs/FusionStats."""

from __future__ import annotations

import numpy as np
from gevbev_msgs.msg import FusionStats

from gevbev_core.cooperative import Arrival, FusedBoxes, FusionOutcome
from gevbev_ros.bridge.arrays import to_seq
from gevbev_ros.bridge.geometry import header


def fusion_stats_to_msg(
    outcome: FusionOutcome,
    boxes: FusedBoxes | None,
    latency_ms: float,
    frame_id: str,
    rejected: int = 0,
) -> FusionStats:
    """FusionStats of one fused request: per fused sender its bytes and cells, what was
    dropped, the refinement's counts (boxes: the stage-two result, None if not fused);
    rejected: responses the trust checks refused so far."""
    p, stats = outcome.pending, outcome.result.stats
    request, used = p.request, outcome.used

    def per_sender(values: list[int]) -> object:
        return to_seq(np.asarray(values, np.int64), np.uint32)

    return FusionStats(
        header=header(request.stamp_ns, frame_id),
        ego_id=request.ego_id,
        request_seq=request.seq,
        mode=p.mode,
        strategy=int(request.strategy),
        u_threshold=float(request.u_threshold),
        road_requested=int(request.road_mask.sum()),
        object_requested=int(request.object_mask.sum()),
        senders=[a.sender_id for a in used],
        response_bytes=per_sender([a.wire.total for a in used]),
        road_bytes=per_sender([a.wire.road for a in used]),
        object_bytes=per_sender([a.wire.object for a in used]),
        road_cells=per_sender([stats.cells_by_sender[a.sender_id][0] for a in used]),
        object_cells=per_sender([stats.cells_by_sender[a.sender_id][1] for a in used]),
        stage_two_bytes=per_sender([a.wire.stage_two for a in used]),
        keypoints_used=boxes.keypoints_used if boxes is not None else 0,
        boxes_refined=boxes.refined if boxes is not None else 0,
        responses_late=stats.late,
        responses_invalid=outcome.invalid,
        missing=list(stats.missing),
        latency_ms=float(latency_ms),
        security_bytes=per_sender([a.wire.security for a in used]),
        responses_rejected=int(rejected),
        byte_budget=int(request.byte_budget),
        cells_omitted=per_sender([_omitted(a) for a in used]),
    )


def _omitted(arrival: Arrival) -> int:
    r = arrival.response
    return 0 if r is None else r.omitted.road + r.omitted.object
