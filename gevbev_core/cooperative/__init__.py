"""The nodes' cooperative logic: request planning, pending table, fusion outcome, responder."""

from gevbev_core.cooperative.budget import BudgetEstimator, fit_to_budget
from gevbev_core.cooperative.outcome import (
    BoxFusion,
    FusedBoxes,
    FusionOutcome,
    Refiner,
    fuse_boxes,
    fuse_pending,
)
from gevbev_core.cooperative.own import OwnShares
from gevbev_core.cooperative.pending import Admission, Arrival, Pending, PendingTable, WireSize
from gevbev_core.cooperative.planner import EgoView, RequestMode, RequestPlanner
from gevbev_core.cooperative.responder import (
    Answer,
    AnswerKind,
    AnswerTimes,
    FrameEvidence,
    Responder,
)
from gevbev_core.cooperative.session import Admitted, EgoSession

__all__ = [
    "Admission",
    "Admitted",
    "Answer",
    "AnswerKind",
    "AnswerTimes",
    "Arrival",
    "BoxFusion",
    "BudgetEstimator",
    "EgoSession",
    "EgoView",
    "FrameEvidence",
    "FusedBoxes",
    "FusionOutcome",
    "OwnShares",
    "Pending",
    "PendingTable",
    "Refiner",
    "RequestMode",
    "RequestPlanner",
    "Responder",
    "WireSize",
    "fit_to_budget",
    "fuse_boxes",
    "fuse_pending",
]
