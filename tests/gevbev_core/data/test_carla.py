"""CARLA <-> REP-103 conversion: hand-computed poses, points, boxes and handedness."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gevbev_core.data.carla import (
    CarlaVehicles,
    boxes_to_carla_vehicles,
    carla_matrix_to_rep103,
    carla_points_to_rep103,
    carla_pose_to_matrix,
    carla_vehicles_to_boxes,
    matrix_to_carla_pose,
    relative_transform,
    rep103_matrix_to_carla,
    rep103_points_to_carla,
)


def _ref_carla_matrix(pose: list[float]) -> np.ndarray:
    """Slow reference: CARLA's rotation as a product of elementary rotations.

    CARLA (Unreal) applies roll about x, then pitch about y, then yaw about z; in its
    left-handed frame the matrices below are the ones matching OpenCOOD's x_to_world.
    """
    x, y, z, roll, yaw, pitch = pose
    r, yw, p = (math.radians(v) for v in (roll, yaw, pitch))
    rz = np.array([[math.cos(yw), -math.sin(yw), 0], [math.sin(yw), math.cos(yw), 0], [0, 0, 1]])
    ry = np.array([[math.cos(p), 0, -math.sin(p)], [0, 1, 0], [math.sin(p), 0, math.cos(p)]])
    rx = np.array([[1, 0, 0], [0, math.cos(r), math.sin(r)], [0, -math.sin(r), math.cos(r)]])
    t = np.eye(4)
    t[:3, :3] = rz @ ry @ rx
    t[:3, 3] = (x, y, z)
    return t


def test_pure_yaw_90_hand_computed() -> None:
    t = carla_pose_to_matrix([1.0, 2.0, 3.0, 0.0, 90.0, 0.0])
    expected = np.array([[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1.0]])
    np.testing.assert_allclose(t, expected, atol=1e-12)
    rep = carla_matrix_to_rep103(t)
    expected_rep = np.array([[0, 1, 0, 1], [-1, 0, 0, -2], [0, 0, 1, 3], [0, 0, 0, 1.0]])
    np.testing.assert_allclose(rep, expected_rep, atol=1e-12)
    # CARLA yaw +90 deg (clockwise from above) is REP-103 yaw -90 deg.
    assert math.degrees(math.atan2(rep[1, 0], rep[0, 0])) == pytest.approx(-90.0)


def test_pure_pitch_and_roll_hand_computed() -> None:
    # pitch +90: the nose (x) points up.
    t = carla_pose_to_matrix([0, 0, 0, 0, 0, 90.0])
    np.testing.assert_allclose(t[:3, :3], [[0, 0, -1], [0, 1, 0], [1, 0, 0]], atol=1e-12)
    # roll +90 by the formula: y (right) goes to -z.
    t = carla_pose_to_matrix([0, 0, 0, 90.0, 0, 0])
    np.testing.assert_allclose(t[:3, :3], [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-12)


def test_formula_matches_elementary_rotations() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        pose = [*rng.uniform(-100, 100, 3), *rng.uniform(-180, 180, 2), rng.uniform(-89, 89)]
        np.testing.assert_allclose(carla_pose_to_matrix(pose), _ref_carla_matrix(pose), atol=1e-12)


def test_point_mirror() -> None:
    p = np.array([[1.0, 2.0, 3.0]], np.float32)
    out = carla_points_to_rep103(p)
    np.testing.assert_array_equal(out, [[1.0, -2.0, 3.0]])
    assert out.dtype == np.float32
    np.testing.assert_array_equal(rep103_points_to_carla(out), p)
    assert p[0, 1] == 2.0  # the input is not modified
    assert carla_points_to_rep103(np.zeros((0, 3))).shape == (0, 3)


def test_relative_transform_hand_computed() -> None:
    # A sits at CARLA (10, 0, 0) facing +x; B at the origin facing CARLA +y (yaw 90).
    t_a = carla_pose_to_matrix([10.0, 0, 0, 0, 0, 0])
    t_b = carla_pose_to_matrix([0, 0, 0, 0, 90.0, 0])
    t_ab = relative_transform(t_a, t_b)
    np.testing.assert_allclose(t_ab, np.linalg.inv(t_b) @ t_a)
    # A's origin is 10 m to B's LEFT: CARLA y = -10 (y is right) ...
    np.testing.assert_allclose(t_ab[:3, 3], [0, -10, 0], atol=1e-12)
    # A faces world +x, which is B's left too: CARLA -y_b.
    np.testing.assert_allclose(t_ab[:3, 0], [0, -1, 0], atol=1e-12)
    # In REP-103 (y is left) both are +y.
    rep_ab = relative_transform(carla_matrix_to_rep103(t_a), carla_matrix_to_rep103(t_b))
    np.testing.assert_allclose(rep_ab[:3, 3], [0, 10, 0], atol=1e-12)
    np.testing.assert_allclose(rep_ab[:3, 0], [0, 1, 0], atol=1e-12)


def test_lidar_to_lidar_transform_agrees_in_both_conventions() -> None:
    rng = np.random.default_rng(1)
    for _ in range(10):
        pa = [*rng.uniform(-50, 50, 3), *rng.uniform(-180, 180, 2), rng.uniform(-30, 30)]
        pb = [*rng.uniform(-50, 50, 3), *rng.uniform(-180, 180, 2), rng.uniform(-30, 30)]
        ta, tb = carla_pose_to_matrix(pa), carla_pose_to_matrix(pb)
        pts_c = rng.uniform(-20, 20, (50, 3))
        t_c = relative_transform(ta, tb)
        in_b_carla = pts_c @ t_c[:3, :3].T + t_c[:3, 3]
        t_r = relative_transform(carla_matrix_to_rep103(ta), carla_matrix_to_rep103(tb))
        pts_r = carla_points_to_rep103(pts_c)
        in_b_rep = pts_r @ t_r[:3, :3].T + t_r[:3, 3]
        np.testing.assert_allclose(carla_points_to_rep103(in_b_carla), in_b_rep, atol=1e-9)


def test_rep103_rotation_is_right_handed() -> None:
    rng = np.random.default_rng(2)
    for _ in range(10):
        pose = [0, 0, 0, *rng.uniform(-180, 180, 2), rng.uniform(-89, 89)]
        r = carla_matrix_to_rep103(carla_pose_to_matrix(pose))[:3, :3]
        assert np.linalg.det(r) == pytest.approx(1.0)
        np.testing.assert_allclose(np.cross(r[:, 0], r[:, 1]), r[:, 2], atol=1e-12)
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)


def test_pose_round_trip_and_conjugation_inverse() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        pose = np.array(
            [*rng.uniform(-300, 300, 3), *rng.uniform(-179, 179, 2), rng.uniform(-85, 85)]
        )
        t = carla_pose_to_matrix(pose)
        np.testing.assert_allclose(matrix_to_carla_pose(t), pose, atol=1e-9)
        np.testing.assert_allclose(rep103_matrix_to_carla(carla_matrix_to_rep103(t)), t)
    # REP-103 yaw is minus CARLA yaw, roll flips too, pitch stays.
    t = carla_matrix_to_rep103(carla_pose_to_matrix([0, 0, 0, 10.0, 30.0, 20.0]))
    back = matrix_to_carla_pose(t)  # read the REP matrix with the same Euler formula
    np.testing.assert_allclose(back[3:], [-10.0, -30.0, 20.0], atol=1e-9)


def _vehicles(rows: list[list[float]]) -> CarlaVehicles:
    a = np.array(rows, np.float64).reshape(-1, 4, 3)
    return CarlaVehicles(a[:, 0], a[:, 1], a[:, 2], a[:, 3])


def test_vehicle_box_hand_computed() -> None:
    v = _vehicles([[10, 5, 0], [0.5, 0.1, 0.7], [0, 90, 0], [2.45, 1.06, 0.75]])
    box = carla_vehicles_to_boxes(v)[0]
    # OpenCOOD: centre = location + center along the world axes, then mirrored.
    np.testing.assert_allclose(box, [10.5, -5.1, 0.7, 4.9, 2.12, 1.5, -math.pi / 2], atol=1e-12)
    box = carla_vehicles_to_boxes(v, center_in_vehicle_frame=True)[0]
    # offset (0.5 forward, 0.1 right) of a car facing CARLA +y is world (-0.1, +0.5).
    np.testing.assert_allclose(box, [9.9, -5.5, 0.7, 4.9, 2.12, 1.5, -math.pi / 2], atol=1e-12)


def _ref_corners_opencood(loc, ctr, ang, ext) -> np.ndarray:  # type: ignore[no-untyped-def]
    """OpenCOOD-style corners [8, 3] in CARLA world: object pose matrix times +-extent."""
    t = _ref_carla_matrix([loc[0] + ctr[0], loc[1] + ctr[1], loc[2] + ctr[2], *ang])
    signs = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)])
    local = signs * np.asarray(ext)
    return local @ t[:3, :3].T + t[:3, 3]


def _box_corners(b: np.ndarray) -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)])
    local = signs * b[3:6] / 2
    c, s = math.cos(b[6]), math.sin(b[6])
    r = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return local @ r.T + b[:3]


def test_boxes_match_opencood_corners() -> None:
    rng = np.random.default_rng(4)
    n = 25
    loc = rng.uniform(-200, 200, (n, 3))
    ctr = np.c_[rng.uniform(-0.3, 0.3, (n, 2)), rng.uniform(0.5, 1.0, n)]
    ang = np.c_[np.zeros(n), rng.uniform(-180, 180, n), np.zeros(n)]
    ext = rng.uniform(0.5, 3.0, (n, 3))
    boxes = carla_vehicles_to_boxes(CarlaVehicles(loc, ctr, ang, ext))
    for i in range(n):
        ref = carla_points_to_rep103(_ref_corners_opencood(loc[i], ctr[i], ang[i], ext[i]))
        # The mirror swaps which corner is which; compare the corner sets.
        got = _box_corners(boxes[i])
        order = lambda a: a[np.lexsort(np.round(a, 6).T)]  # noqa: E731
        np.testing.assert_allclose(order(got), order(ref), atol=1e-9)


def test_boxes_round_trip_and_empty() -> None:
    rng = np.random.default_rng(5)
    b = np.c_[rng.uniform(-100, 100, (30, 3)), rng.uniform(1, 5, (30, 3)), rng.uniform(-3, 3, 30)]
    b[:, 6] = (b[:, 6] + np.pi) % (2 * np.pi) - np.pi
    v = boxes_to_carla_vehicles(b)
    np.testing.assert_allclose(v.center[:, :2], 0.0)
    np.testing.assert_allclose(v.angle[:, [0, 2]], 0.0)
    for flag in (False, True):
        np.testing.assert_allclose(
            carla_vehicles_to_boxes(v, center_in_vehicle_frame=flag), b, atol=1e-9
        )
    empty = boxes_to_carla_vehicles(np.zeros((0, 7)))
    assert len(empty) == 0
    assert carla_vehicles_to_boxes(empty).shape == (0, 7)


def test_bad_shapes() -> None:
    with pytest.raises(ValueError, match="6 values"):
        carla_pose_to_matrix([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="4x4"):
        matrix_to_carla_pose(np.eye(3))
    with pytest.raises(ValueError, match="extent"):
        CarlaVehicles(np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((1, 3)))
