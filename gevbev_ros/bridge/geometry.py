"""Stamps, poses and transforms: int nanoseconds and 4x4 matrices <-> ROS messages."""

from __future__ import annotations

from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, Quaternion, Transform, TransformStamped, Vector3
from numpy.typing import NDArray
from std_msgs.msg import Header

F64 = NDArray[np.float64]


def time_from_ns(stamp_ns: int) -> Time:
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def ns_from_time(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def header(stamp_ns: int, frame_id: str) -> Header:
    return Header(stamp=time_from_ns(stamp_ns), frame_id=frame_id)


def quaternion_from_matrix(rot: F64) -> F64:
    """(x, y, z, w) unit quaternion of a 3x3 rotation matrix (w >= 0)."""
    m = np.asarray(rot, np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
    quat = np.array(q, np.float64)
    quat /= np.linalg.norm(quat)
    return quat if quat[3] >= 0 else -quat


def matrix_from_quaternion(x: float, y: float, z: float, w: float) -> F64:
    """3x3 rotation matrix of a (not necessarily normalised) quaternion."""
    q = np.array([x, y, z, w], np.float64)
    n = np.linalg.norm(q)
    if n == 0:
        raise ValueError("zero quaternion")
    x, y, z, w = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_from_matrix(t: F64) -> Pose:
    qx, qy, qz, qw = quaternion_from_matrix(t[:3, :3])
    return Pose(
        position=Point(x=float(t[0, 3]), y=float(t[1, 3]), z=float(t[2, 3])),
        orientation=Quaternion(x=float(qx), y=float(qy), z=float(qz), w=float(qw)),
    )


def _rigid(q: Any, p: Any) -> F64:
    """4x4 matrix of a rotation quaternion q (x, y, z, w) and a translation p (x, y, z)."""
    t = np.eye(4)
    t[:3, :3] = matrix_from_quaternion(q.x, q.y, q.z, q.w)
    t[:3, 3] = [p.x, p.y, p.z]
    return t


def matrix_from_pose(pose: Any) -> F64:
    """4x4 matrix of a geometry_msgs/Pose (rclpy or rosbags instance)."""
    return _rigid(pose.orientation, pose.position)


def matrix_from_transform(tf: Any) -> F64:
    """4x4 T_parent_from_child of a geometry_msgs/TransformStamped (transform_stamped's
    inverse)."""
    return _rigid(tf.transform.rotation, tf.transform.translation)


def transform_stamped(t: F64, stamp_ns: int, parent: str, child: str) -> TransformStamped:
    """TransformStamped of child in parent (t maps child coordinates into parent)."""
    pose = pose_from_matrix(t)
    return TransformStamped(
        header=header(stamp_ns, parent),
        child_frame_id=child,
        transform=Transform(
            translation=Vector3(x=pose.position.x, y=pose.position.y, z=pose.position.z),
            rotation=pose.orientation,
        ),
    )
