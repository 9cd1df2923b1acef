"""Request planning: the ego's CPM requests of one frame, per request mode."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from gevbev_core.cpm.fusion import GridEvidence
from gevbev_core.cpm.select import CpmRequestData, Strategy, make_request
from gevbev_core.data.types import F64, GridSpec
from gevbev_core.errors import ConfigError

__all__ = ["EgoView", "RequestMode", "RequestPlanner"]

BoolA = NDArray[np.bool_]


class RequestMode(StrEnum):
    """How the ego asks: CPM_all (uncertain cells of the whole grid), CPM_road (uncertain
    HD-map road cells), share-all (every cell: the baseline)."""

    CPM_ALL = "cpm_all"
    CPM_ROAD = "cpm_road"
    SHARE_ALL = "share_all"


@dataclass(frozen=True)
class EgoView:
    """The ego's own evidence of one frame on the request grid (its sensor frame).

    t_map_from_ego float64[4, 4]; road / object: GridEvidence over grid; road_cells bool[H*W]:
    the HD map's road cells in this frame (road_cells_in_frame), None without an HD map (no
    CPM_road request then); nu: the range (m) of the ego's road and object fields."""

    stamp_ns: int
    t_map_from_ego: F64
    grid: GridSpec
    road: GridEvidence
    object: GridEvidence
    road_cells: BoolA | None = None
    nu: tuple[float, float] = (2.0, 2.0)

    def __post_init__(self) -> None:
        n = self.grid.num_cells
        for name in ("road", "object"):
            if getattr(self, name).evidence.shape[0] != n:
                raise ValueError(f"EgoView.{name} must cover the grid's {n} cells")
        if self.road_cells is not None and self.road_cells.shape != (n,):
            raise ValueError(f"EgoView.road_cells must be bool[{n}]")


class RequestPlanner:
    """Makes the ego's requests: per mode the cells to ask for, a fresh sequence number, the
    deadline and whether the answers carry the stage-two share.

    u_ego: request cells whose uncertainty is >= u_ego (CPM_all, CPM_road); deadline_ns: how
    long after `now_ns` answers are fused (None: no deadline); stage_two_mode: the mode whose
    answers carry proposals and keypoints (None: none). These can change between frames
    (live parameters); a plan reads them once.
    """

    def __init__(
        self,
        ego_id: str,
        *,
        u_ego: float = 0.5,
        deadline_ns: int | None = 50_000_000,
        stage_two_mode: RequestMode | None = None,
        recipients: tuple[str, ...] = (),
    ) -> None:
        if not ego_id:
            raise ConfigError("RequestPlanner: ego_id is required")
        self.ego_id = ego_id
        self.u_ego = float(u_ego)
        self.deadline_ns = deadline_ns
        self.stage_two_mode = stage_two_mode
        self.recipients = tuple(recipients)
        self.seq = 0
        self.validate()

    def validate(self) -> None:
        """ConfigError for settings out of range."""
        if not 0.0 <= self.u_ego <= 1.0:
            raise ConfigError(f"RequestPlanner: u_ego {self.u_ego} not in [0, 1]")
        if self.deadline_ns is not None and self.deadline_ns <= 0:
            raise ConfigError(f"RequestPlanner: deadline_ns {self.deadline_ns} must be > 0")

    def plan(
        self,
        view: EgoView,
        mode: RequestMode,
        *,
        now_ns: int = 0,
        u_ego: float | None = None,
        byte_budget: int = 0,
    ) -> CpmRequestData | None:
        """The request of `mode` for this frame (None: CPM_road without the HD map's road
        cells). now_ns: the time the request goes out (its deadline counts from there, in
        the clock the answers' arrival times will use); u_ego overrides the planner's;
        byte_budget: the most bytes per response (0: unlimited; a BudgetEstimator's)."""
        u_thr = self.u_ego if u_ego is None else float(u_ego)
        if mode is RequestMode.SHARE_ALL:
            full = np.ones(view.grid.num_cells, np.bool_)
            masks, u_thr, strategy = (full, full.copy()), 0.0, Strategy.ALL
        else:
            if mode is RequestMode.CPM_ROAD and view.road_cells is None:
                return None
            cared = view.road_cells if mode is RequestMode.CPM_ROAD else None
            strategy = Strategy.ROAD if mode is RequestMode.CPM_ROAD else Strategy.ALL
            masks = (
                make_request(view.road.uncertainty(), cared, u_thr),
                make_request(view.object.uncertainty(), cared, u_thr),
            )
        self.seq = (self.seq + 1) % 2**32
        deadline = None if self.deadline_ns is None else now_ns + self.deadline_ns
        return CpmRequestData(
            ego_id=self.ego_id,
            seq=self.seq,
            stamp_ns=view.stamp_ns,
            t_map_from_ego=view.t_map_from_ego,
            grid=view.grid,
            u_threshold=u_thr,
            strategy=strategy,
            road_mask=masks[0],
            object_mask=masks[1],
            deadline_ns=deadline,
            stage_two=mode is self.stage_two_mode,
            recipients=self.recipients,
            byte_budget=byte_budget,
        )
