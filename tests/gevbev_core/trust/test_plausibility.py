from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gevbev_core.cpm.select import (
    CpmRequestData,
    CpmResponseData,
    LayerEvidence,
    StageTwoShare,
    Strategy,
)
from gevbev_core.data.types import GridSpec
from gevbev_core.model.heads.keypoints import Keypoints
from gevbev_core.trust import PlausibilityLimits, Reason, check_response

GRID = GridSpec.centered(50.0, 0.4)  # 250 x 250, ego frame


def pose(x: float, y: float, yaw: float = 0.0) -> np.ndarray:
    t = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:2, 3] = x, y
    return t


def request() -> CpmRequestData:
    mask = np.ones(GRID.num_cells, bool)
    return CpmRequestData("641", 7, 0, pose(100.0, 200.0), GRID, 0.5, Strategy.ALL, mask, mask)


def cell_at(x: float, y: float) -> int:
    """Request-grid cell of ego-frame (x, y)."""
    (c,), _ = GRID.cell_of(np.array([[x, y]]))
    return int(c)


def response(sender_pose: np.ndarray, cells: list[int], share: StageTwoShare | None = None,
             evidence: float = 3.0) -> CpmResponseData:  # fmt: skip
    c = np.array(sorted(cells), np.uint32)
    layer = LayerEvidence(c, np.full((len(c), 2), evidence, np.float32))
    return CpmResponseData("650", "641", 7, 0, sender_pose, 1.0, layer, LayerEvidence(), share)


def share(boxes: list[list[float]], xyz: list[list[float]] | None = None) -> StageTwoShare:
    b = np.array(boxes, np.float64).reshape(-1, 7)
    kp = None
    if xyz is not None:
        p = np.array(xyz, np.float32).reshape(-1, 3)
        kp = Keypoints(p, np.zeros((len(p), 4), np.float32), "cav_650/lidar")
    return StageTwoShare(b, np.full(len(b), 0.8), kp)


CAR = [5.0, 2.0, 0.0, 4.5, 1.9, 1.6, 0.3]


def test_an_honest_response_is_plausible() -> None:
    # sender 30 m ahead of the ego, rotated 90 degrees; it answers cells near itself
    sender = pose(130.0, 200.0, np.pi / 2)
    r = response(sender, [cell_at(30.0, 10.0), cell_at(45.0, -20.0), cell_at(-10.0, 0.0)],
                 share(CAR * 2, [[5.0, 2.0, 0.5], [-40.0, 55.0, -1.0]]))  # fmt: skip
    assert check_response(r, request()) is None


@pytest.mark.parametrize(
    "make, reason",
    [
        (lambda: response(pose(500.0, 200.0), []), Reason.OUT_OF_RANGE),
        # the ego at (100, 200), the sender at (130, 200): ego-frame x = -45 m lies 75 m behind
        # the sender, beyond its 60 m observable square
        (
            lambda: response(pose(130.0, 200.0), [cell_at(-45.0, 0.0)]),
            Reason.OUTSIDE_OBSERVABLE_AREA,
        ),
        (
            lambda: response(pose(130.0, 200.0), [cell_at(10.0, 0.0)], evidence=-1.0),
            Reason.ABSURD_EVIDENCE,
        ),
        (
            lambda: response(pose(130.0, 200.0), [cell_at(10.0, 0.0)], evidence=1e9),
            Reason.ABSURD_EVIDENCE,
        ),
        (
            lambda: response(pose(130.0, 200.0), [], share([[5, 2, 0, 400.0, 2, 1.6, 0]])),
            Reason.ABSURD_BOXES,
        ),
        (
            lambda: response(pose(130.0, 200.0), [], share([[5, 2, 0, 4.5, 0.0, 1.6, 0]])),
            Reason.ABSURD_BOXES,
        ),
        (
            lambda: response(pose(130.0, 200.0), [], share([[900, 2, 0, 4.5, 1.9, 1.6, 0]])),
            Reason.ABSURD_BOXES,
        ),
        (
            lambda: response(pose(130.0, 200.0), [], share([[5, 2, 50, 4.5, 1.9, 1.6, 0]])),
            Reason.ABSURD_BOXES,
        ),
        (
            lambda: response(pose(130.0, 200.0), [], share([CAR], [[0, 0, 0], [0, 1e5, 0]])),
            Reason.ABSURD_KEYPOINTS,
        ),
    ],
)
def test_implausible_responses(make, reason: Reason) -> None:
    assert check_response(make(), request()) is reason


def test_limits_are_parameters() -> None:
    r = response(pose(500.0, 200.0), [])
    assert check_response(r, request(), PlausibilityLimits(comm_range_m=1000.0)) is None
    bad_score = dataclasses.replace(
        response(pose(130.0, 200.0), [], share([CAR])),
        share=StageTwoShare(np.array([CAR]), np.array([1.5])),
    )
    assert check_response(bad_score, request()) is Reason.ABSURD_BOXES
