"""The one place where CARLA's left-handed frames meet REP-103 (poses, points, vehicle boxes)."""

# Conventions.
# CARLA (and so OPV2V / OpenCOOD) is LEFT-handed: x forward, y right, z up; a positive yaw turns
# x toward +y, i.e. clockwise seen from above. REP-103 is right-handed: x forward, y left, z up;
# positive yaw is counter-clockwise. With F = diag(1, -1, 1) (mirror of y):
#   point:  p_rep = F p_carla                     (y -> -y)
#   pose:   T_rep = F4 T_carla F4, F4 = diag(1, -1, 1, 1)  (yaw -> -yaw, roll -> -roll, pitch kept)
# so that T_rep p_rep = F (T_carla p_carla): a pose maps the same physical point either way.
# Relative transforms follow OpenCOOD: T_a_to_b = inv(T_b) @ T_a, in either convention.

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gevbev_core.data.types import F64, wrap_angle

__all__ = [
    "CarlaVehicles",
    "boxes_to_carla_vehicles",
    "carla_matrix_to_rep103",
    "carla_points_to_rep103",
    "carla_pose_to_matrix",
    "carla_vehicles_to_boxes",
    "matrix_to_carla_pose",
    "relative_transform",
    "rep103_matrix_to_carla",
    "rep103_points_to_carla",
]

_F4 = np.diag([1.0, -1.0, 1.0, 1.0])


def carla_pose_to_matrix(pose: Sequence[float] | NDArray[np.floating]) -> F64:
    """Float64[4, 4] CARLA-frame transform of an OPV2V pose [x, y, z, roll, yaw, pitch] (deg).

    Same matrix as OpenCOOD's x_to_world: the pose's frame -> CARLA world, both left-handed.
    """
    p = np.asarray(pose, np.float64).reshape(-1)
    if p.shape != (6,):
        raise ValueError(f"a CARLA pose has 6 values [x, y, z, roll, yaw, pitch], got {p.shape}")
    x, y, z = p[:3]
    r, yw, pt = np.radians(p[3:6])
    cr, sr, cy, sy, cp, sp = np.cos(r), np.sin(r), np.cos(yw), np.sin(yw), np.cos(pt), np.sin(pt)
    t = np.eye(4)
    t[:3, :3] = [
        [cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr],
        [sp, -cp * sr, cp * cr],
    ]
    t[:3, 3] = (x, y, z)
    return t


def matrix_to_carla_pose(t: NDArray[np.floating]) -> F64:
    """Float64[6] [x, y, z, roll, yaw, pitch] (deg) of a CARLA-frame 4x4; inverse of the above.

    Pitch is taken in [-90, 90] deg (R[2, 0] = sin(pitch)); yaw and roll in (-180, 180].
    """
    m = np.asarray(t, np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"expected a 4x4 matrix, got {m.shape}")
    pitch = np.arcsin(np.clip(m[2, 0], -1.0, 1.0))
    yaw = np.arctan2(m[1, 0], m[0, 0])
    roll = np.arctan2(-m[2, 1], m[2, 2])
    return np.array([m[0, 3], m[1, 3], m[2, 3], *np.degrees([roll, yaw, pitch])])


def carla_matrix_to_rep103(t: NDArray[np.floating]) -> F64:
    """Float64[4, 4]: a CARLA-frame rigid transform expressed between the REP-103 mirrors."""
    return np.asarray(_F4 @ np.asarray(t, np.float64) @ _F4, np.float64)


def rep103_matrix_to_carla(t: NDArray[np.floating]) -> F64:
    """Float64[4, 4]: inverse of carla_matrix_to_rep103 (the conjugation is its own inverse)."""
    return carla_matrix_to_rep103(t)


def carla_points_to_rep103(xyz: NDArray[np.floating]) -> NDArray[np.floating]:
    """Points [N, 3] (any float dtype, kept) with y -> -y; a new array."""
    out = np.array(xyz, copy=True)
    out[:, 1] *= -1
    return out


def rep103_points_to_carla(xyz: NDArray[np.floating]) -> NDArray[np.floating]:
    """Points [N, 3] with y -> -y (the mirror is its own inverse); a new array."""
    return carla_points_to_rep103(xyz)


def relative_transform(t_a: NDArray[np.floating], t_b: NDArray[np.floating]) -> F64:
    """Float64[4, 4] T_a_to_b = inv(T_b) @ T_a for two frame -> world poses (OpenCOOD x1_to_x2)."""
    return np.asarray(np.linalg.inv(t_b) @ t_a, np.float64)


@dataclass(frozen=True)
class CarlaVehicles:
    """OPV2V `vehicles` entries as arrays, CARLA world frame, all float64[N, 3].

    location: the actor's origin; center: the bounding-box centre offset from it; angle:
    [roll, yaw, pitch] deg; extent: HALF length, width, height (m).
    """

    location: F64
    center: F64
    angle: F64
    extent: F64

    def __post_init__(self) -> None:
        n = self.location.shape[0]
        for name in ("location", "center", "angle", "extent"):
            a = getattr(self, name)
            if a.shape != (n, 3):
                raise ValueError(f"CarlaVehicles.{name} must be [{n}, 3], got {a.shape}")

    def __len__(self) -> int:
        return int(self.location.shape[0])


def _yaw_rotate(v: F64, yaw_rad: F64) -> F64:
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1], v[:, 2]], axis=1)


def carla_vehicles_to_boxes(
    vehicles: CarlaVehicles, *, center_in_vehicle_frame: bool = False
) -> F64:
    """Float64[N, 7] REP-103 world boxes (x, y, z, l, w, h, yaw rad) of OPV2V vehicle entries.

    The box centre, as in OpenCOOD's project_world_objects (which defines the OPV2V ground truth
    every published number is measured against), is location + center added along the WORLD
    axes. CARLA itself gives bounding_box.location in the actor's frame; pass
    center_in_vehicle_frame=True to rotate the offset by the vehicle's yaw first. On OPV2V the
    x/y offsets are ~1e-3 m, so the two agree to millimetres. Sizes are 2 * extent; the box is
    upright, yaw_rep = -yaw_carla (roll and pitch of the vehicle are dropped).
    """
    yaw_c = np.radians(vehicles.angle[:, 1])
    offset = _yaw_rotate(vehicles.center, yaw_c) if center_in_vehicle_frame else vehicles.center
    ctr = vehicles.location + offset
    out = np.empty((len(vehicles), 7))
    out[:, 0], out[:, 1], out[:, 2] = ctr[:, 0], -ctr[:, 1], ctr[:, 2]
    out[:, 3:6] = 2.0 * vehicles.extent
    out[:, 6] = wrap_angle(-yaw_c)
    return out


def boxes_to_carla_vehicles(boxes: ArrayLike) -> CarlaVehicles:
    """OPV2V vehicle entries of REP-103 world boxes float64[N, 7]; inverse of the above.

    The actor origin is put at the centre of the box's bottom face (center = [0, 0, h/2]) with
    roll = pitch = 0, like CARLA vehicles; both centre conventions then give the same box.
    """
    b = np.asarray(boxes, np.float64).reshape(-1, 7)
    n = b.shape[0]
    half_h = b[:, 5] / 2.0
    location = np.stack([b[:, 0], -b[:, 1], b[:, 2] - half_h], axis=1)
    center = np.stack([np.zeros(n), np.zeros(n), half_h], axis=1)
    angle = np.stack([np.zeros(n), np.degrees(wrap_angle(-b[:, 6])), np.zeros(n)], axis=1)
    return CarlaVehicles(location, center, angle, b[:, 3:6] / 2.0)
