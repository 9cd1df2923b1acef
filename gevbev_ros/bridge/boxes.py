"""gevbev_core Boxes3D <-> gevbev_msgs/BoxArray, and RViz markers of boxes."""

from __future__ import annotations

from typing import Any

import numpy as np
from gevbev_msgs.msg import BoxArray
from visualization_msgs.msg import Marker, MarkerArray

from gevbev_core.data.types import Boxes3D
from gevbev_ros.bridge.arrays import from_seq, to_seq
from gevbev_ros.bridge.geometry import header, pose_from_matrix


def to_box_array(boxes: Boxes3D, stamp_ns: int, scores: Any = None) -> BoxArray:
    n = len(boxes)
    score = np.ones(n, np.float32) if scores is None else np.asarray(scores, np.float32)
    return BoxArray(
        header=header(stamp_ns, boxes.frame_id),
        centers=to_seq(boxes.data[:, :3].ravel(), np.float32),
        sizes=to_seq(boxes.data[:, 3:6].ravel(), np.float32),
        yaws=to_seq(boxes.data[:, 6], np.float32),
        scores=to_seq(score, np.float32),
        ids=to_seq(boxes.ids, np.int32),
        labels=to_seq(boxes.labels, np.uint8),
    )


def from_box_array(msg: Any) -> tuple[Boxes3D, np.ndarray]:
    """(boxes, scores float32[N]) of a BoxArray; ValueError if the arrays disagree in length."""
    yaws = from_seq(msg.yaws, np.float32)
    n = yaws.size
    arrays = {
        "centers": (from_seq(msg.centers, np.float32), 3 * n),
        "sizes": (from_seq(msg.sizes, np.float32), 3 * n),
        "scores": (from_seq(msg.scores, np.float32), n),
        "ids": (from_seq(msg.ids, np.int32), n),
        "labels": (from_seq(msg.labels, np.uint8), n),
    }
    for name, (arr, size) in arrays.items():
        if arr.size != size:
            raise ValueError(
                f"BoxArray.{name} has {arr.size} values, expected {size} for {n} boxes"
            )
    data = np.concatenate(
        [arrays["centers"][0].reshape(n, 3), arrays["sizes"][0].reshape(n, 3), yaws[:, None]],
        axis=1,
    ).astype(np.float64)
    boxes = Boxes3D(
        data, msg.header.frame_id, arrays["ids"][0].astype(np.int64), arrays["labels"][0].copy()
    )
    return boxes, arrays["scores"][0].copy()


def box_markers(
    boxes: Boxes3D, stamp_ns: int, ns: str, rgba: tuple[float, float, float, float]
) -> MarkerArray:
    """One CUBE marker per box plus a DELETEALL first, so stale boxes vanish in RViz."""
    from geometry_msgs.msg import Vector3
    from std_msgs.msg import ColorRGBA

    markers = [Marker(header=header(stamp_ns, boxes.frame_id), ns=ns, action=Marker.DELETEALL)]
    color = ColorRGBA(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])
    for k, row in enumerate(boxes.data):
        t = np.eye(4)
        c, s = np.cos(row[6]), np.sin(row[6])
        t[:2, :2] = [[c, -s], [s, c]]
        t[:3, 3] = row[:3]
        markers.append(
            Marker(
                header=header(stamp_ns, boxes.frame_id),
                ns=ns,
                id=k,
                type=Marker.CUBE,
                action=Marker.ADD,
                pose=pose_from_matrix(t),
                scale=Vector3(x=float(row[3]), y=float(row[4]), z=float(row[5])),
                color=color,
            )
        )
    return MarkerArray(markers=markers)


def boxes_from_markers(msg: Any) -> Boxes3D:
    """Boxes3D of a MarkerArray's CUBE markers (what box_markers writes: centre, scale = l, w, h,
    yaw from the orientation), in the frame of its first marker; other marker types are
    ignored. ValueError when the markers are in different frames."""
    from gevbev_ros.bridge.geometry import matrix_from_pose

    cubes = [m for m in msg.markers if m.type == Marker.CUBE and m.action == Marker.ADD]
    frames = {m.header.frame_id for m in msg.markers}
    if len(frames) > 1:
        raise ValueError(f"MarkerArray markers in several frames {sorted(frames)}")
    frame = frames.pop() if frames else ""
    if not cubes:
        return Boxes3D.empty(frame)
    rows = []
    for m in cubes:
        t = matrix_from_pose(m.pose)
        yaw = float(np.arctan2(t[1, 0], t[0, 0]))
        rows.append([*t[:3, 3], m.scale.x, m.scale.y, m.scale.z, yaw])
    ids = np.array([m.id for m in cubes], np.int64)
    return Boxes3D(np.array(rows, np.float64), frame, ids, np.zeros(len(cubes), np.uint8))
