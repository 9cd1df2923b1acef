"""Plausibility of a decoded CPM response: could an honest sender have sent it?

A response is implausible when its sender is beyond communication range of the ego, when it
answers cells outside the sender's own observable area (the square its model perceives, in
its sensor frame, plus a margin for the Gaussians' spread), or when its proposals, keypoints
or evidence values are absurd. The defaults fit this model (a +-50 m point range) and the
demo's fleet; docs/security.md lists them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gevbev_core.cpm.select import CpmRequestData, CpmResponseData
from gevbev_core.trust.reasons import Reason

__all__ = ["PlausibilityLimits", "check_response"]


@dataclass(frozen=True)
class PlausibilityLimits:
    comm_range_m: float = 300.0  # sender to ego, in the map's x-y plane (DSRC / C-V2X range)
    observable_extent_m: float = 60.0  # |x|, |y| in the sender's frame: 50 m range + 10 m
    max_box_size_m: tuple[float, float, float] = (20.0, 5.0, 6.0)  # length, width, height
    min_box_size_m: float = 0.05
    max_abs_z_m: float = 10.0  # boxes and keypoints, sender frame
    max_proposals: int = 1000
    max_keypoints: int = 100_000
    max_evidence: float = 1e6  # per cell and class


def check_response(
    response: CpmResponseData,
    request: CpmRequestData,
    limits: PlausibilityLimits | None = None,
) -> Reason | None:
    """None if `response` (to `request`) is plausible, else the first reason it is not."""
    lim = limits or PlausibilityLimits()
    t_sender = response.t_map_from_sender
    gap = t_sender[:2, 3] - request.t_map_from_ego[:2, 3]
    if float(np.hypot(*gap)) > lim.comm_range_m:
        return Reason.OUT_OF_RANGE
    cells = np.concatenate([response.road.cells, response.object.cells]).astype(np.int64)
    if cells.size:
        g = request.grid
        xy = np.stack(
            [g.origin_x + (cells % g.width + 0.5) * g.resolution,
             g.origin_y + (cells // g.width + 0.5) * g.resolution], axis=1,
        )  # fmt: skip
        t = np.linalg.inv(t_sender) @ request.t_map_from_ego
        local = xy @ t[:2, :2].T + t[:2, 3]
        if np.abs(local).max() > lim.observable_extent_m:
            return Reason.OUTSIDE_OBSERVABLE_AREA
    evidence = np.concatenate([response.road.evidence, response.object.evidence])
    if evidence.size and not (np.isfinite(evidence).all() and evidence.min() >= 0
                              and evidence.max() <= lim.max_evidence):  # fmt: skip
        return Reason.ABSURD_EVIDENCE
    share = response.share
    if share is None:
        return None
    b = share.boxes
    if len(b) > lim.max_proposals or (
        len(b)
        and not (
            np.isfinite(b).all()
            and np.abs(b[:, :2]).max() <= lim.observable_extent_m
            and np.abs(b[:, 2]).max() <= lim.max_abs_z_m
            and (b[:, 3:6] >= lim.min_box_size_m).all()
            and (b[:, 3:6] <= np.asarray(lim.max_box_size_m)).all()
            and ((share.scores >= 0) & (share.scores <= 1)).all()
        )
    ):
        return Reason.ABSURD_BOXES
    kp = share.keypoints
    if kp is not None and (
        len(kp.xyz) > lim.max_keypoints
        or (
            len(kp.xyz)
            and (
                np.abs(kp.xyz[:, :2]).max() > lim.observable_extent_m
                or np.abs(kp.xyz[:, 2]).max() > lim.max_abs_z_m
            )
        )
    ):
        return Reason.ABSURD_KEYPOINTS
    return None
