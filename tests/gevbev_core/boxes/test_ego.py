"""The ego's own car: which boxes are dropped and which cells are its footprint."""

from __future__ import annotations

import numpy as np
import pytest

from gevbev_core.boxes.ego import (
    DEFAULT_EGO_SIZE,
    EGO_IOU,
    drop_ego,
    drop_ego_per_cav,
    ego_box,
    ego_box_index,
    ego_cells,
    is_ego,
)
from gevbev_core.data.types import Boxes3D, CavFrame, PointCloud, ScenarioFrame

EGO = np.array([0.0, 0.0, -1.1, 4.6, 2.0, 1.6, 0.0])


def _car(x: float, y: float, yaw: float = 0.0, size: tuple[float, float] = (4.6, 2.0)) -> list:
    return [x, y, -1.1, *size, 1.6, yaw]


def test_the_ego_seen_by_others_is_the_ego() -> None:
    boxes = np.array(
        [
            _car(0.3, -0.2, 0.05),  # the ego seen with a small pose error
            _car(0.0, 0.0, np.pi),  # the ego with the heading flipped
            _car(1.9, 0.9, 0.3),  # centre inside, rotated: still the ego
            _car(0.0, 0.0, 0.0, (1.0, 0.8)),  # a small wrong box on the ego
            _car(3.5, 0.0),  # shifted 3.5 m: IoU 1.1 / 8.1 = 0.14 > 0.1
        ]
    )
    assert is_ego(boxes, EGO).all()


def test_neighbours_are_kept() -> None:
    boxes = np.array(
        [
            _car(0.0, 2.3),  # alongside, 0.3 m gap
            _car(-4.9, 0.0),  # behind, 0.3 m gap
            _car(4.2, 0.0),  # overlaps 0.4 m along x: IoU 0.4 / 8.8 = 0.045
            _car(20.0, -3.0, 1.0),
        ]
    )
    assert not is_ego(boxes, EGO).any()
    iou_edge = 0.8 / (2 * 4.6 - 0.8)  # shift 3.8 m: IoU 0.095 < EGO_IOU, centre outside
    assert iou_edge < EGO_IOU
    assert not is_ego(np.array([_car(3.8, 0.0)]), EGO).any()


def test_drop_ego_keeps_order_and_scores() -> None:
    boxes = np.array([_car(10, 0), _car(0.2, 0.1), _car(-10, 5)])
    b, s = drop_ego(boxes, np.array([0.9, 0.95, 0.3]), EGO)
    np.testing.assert_array_equal(b, boxes[[0, 2]])
    np.testing.assert_array_equal(s, [0.9, 0.3])
    b, s = drop_ego(np.zeros((0, 7)), np.zeros(0), EGO)
    assert b.shape == (0, 7) and s.shape == (0,)
    with pytest.raises(ValueError, match="scores"):
        drop_ego(boxes, np.ones(2), EGO)
    with pytest.raises(ValueError, match="7 values"):
        is_ego(boxes, np.ones(6))


def test_per_cav_drop_moves_the_ego_box_into_each_cav_frame() -> None:
    # A CAV 20 m ahead of the ego, turned by 90 deg: the ego lies at (0, 20) in its frame.
    yaw = np.pi / 2
    t = np.eye(4)
    t[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    t[:2, 3] = (20.0, 0.0)
    coop = np.array([_car(0.0, 20.0, -yaw), _car(0.0, 5.0)])
    own = np.array([_car(8.0, 0.0)])
    (b0, b1), (_, s1) = drop_ego_per_cav([own, coop], [[0.7], [0.99, 0.5]], [np.eye(4), t], EGO)
    np.testing.assert_array_equal(b0, own)
    np.testing.assert_array_equal(b1, coop[1:])
    assert s1.tolist() == [0.5]


def test_footprint_cells_are_the_cell_centres_inside_the_box() -> None:
    xy = np.array([[0.0, 0.0], [2.3, 0.9], [2.3, 1.0], [2.31, 0.0], [0.0, -1.01], [-2.2, -0.9]])
    np.testing.assert_array_equal(ego_cells(xy, EGO), [True, True, True, False, False, True])


def _cav(cav_id: str, x: float, objects: np.ndarray, ids: list[int]) -> CavFrame:
    pose = np.eye(4)
    pose[:3, 3] = (x, 5.0, 0.0)
    lidar = pose.copy()
    lidar[2, 3] = 1.9
    return CavFrame(
        cav_id=cav_id,
        frame_index=0,
        stamp_ns=0,
        lidar_pose=lidar,
        points=PointCloud(np.zeros((0, 3), np.float32), np.zeros(0, np.float32), f"{cav_id}"),
        objects=Boxes3D(objects.reshape(-1, 7), "map", np.array(ids, np.int64)),
        true_ego_pose=pose,
        noisy_ego_pose=pose,
        ego_speed=0.0,
    )


def test_ego_box_of_a_frame_comes_from_the_cav_that_sees_it() -> None:
    seen = np.array([[100.2, 5.1, 0.8, 4.9, 2.1, 1.5, 0.02], [130.0, 5.0, 0.8, 4.0, 1.8, 1.5, 0]])
    ego = _cav("1", 100.0, np.zeros((0, 7)), [])
    coop = _cav("2", 130.0, seen[:1], [1])
    frame = ScenarioFrame("s", 0, 0, (ego, coop))
    box = ego_box(frame)
    np.testing.assert_allclose(box, [0.2, 0.1, 0.8 - 1.9, 4.9, 2.1, 1.5, 0.02], atol=1e-12)
    # Nobody lists the ego: the default size on its true pose.
    alone = ScenarioFrame("s", 0, 0, (ego, _cav("2", 130.0, seen[1:], [2])))
    size = DEFAULT_EGO_SIZE
    want = [0, 0, size[2] / 2 - 1.9, *size, 0]
    np.testing.assert_allclose(ego_box(alone), want, atol=1e-12)
    assert ego_box_index(seen[:, :2], [100.0, 5.0]) == 0
    assert ego_box_index(seen[:, :2], [100.0, 7.0]) is None
    assert ego_box_index(np.zeros((0, 2)), [0.0, 0.0]) is None
