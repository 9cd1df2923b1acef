"""V2V4Real scenario folders (OPV2V tree, 4x4 lidar poses, boxes in the CAV's LiDAR frame)."""

# What differs from OPV2V (checked against the GevBEV and V2V4Real loaders, which call
# OpenCOOD's generate_object_center with the cav-lidar -> ego-lidar matrix for real data):
# - lidar_pose is a 4x4 matrix, LiDAR frame -> world (a 6-vector pose is accepted too);
# - `vehicles` entries are in the CAV's LiDAR frame; centre = location + center, yaw =
#   angle[1] deg, and extent is HALF [l, w, h] along the box's x, y, z: OpenCOOD's create_bbx
#   spans +-extent[0] along x. The "h, w, l" of V2V4Real configs is OpenCOOD's `order: hwl`
#   of its OUTPUT box rows, not of the YAML extent;
# - `obj_type` names the class (Car, Van, Truck, Bus...); no `speed`, no road ground truth.
# Handedness: V2V4Real is recorded by real LiDARs whose drivers output right-handed points
# (x forward, y left, z up), and OpenCOOD's pose formula is the same in either handedness, so by
# default nothing is mirrored. left_handed=True treats the files like CARLA's (points y -> -y,
# poses conjugated by diag(1, -1, 1, 1), yaw -> -yaw), for data converted that way.
# Absent keys: true_ego_pos / predicted_ego_pos -> the lidar pose; ego_speed -> NaN.
# Ground truth rasters: road and vehicles are None (object GT comes from the boxes).

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from gevbev_core.data.carla import (
    carla_matrix_to_rep103,
    carla_pose_to_matrix,
    carla_vehicles_to_boxes,
)
from gevbev_core.data.opv2v import KMH_PER_MS, Opv2vScenario, YamlDoc, parse_vehicles
from gevbev_core.data.types import (
    F64,
    FRAME_PERIOD_NS,
    Boxes3D,
    CavFrame,
    PointCloud,
    lidar_frame_id,
    wrap_angle,
)
from gevbev_core.errors import DataFormatError

__all__ = ["V2v4RealScenario"]


class V2v4RealScenario(Opv2vScenario):
    """One V2V4Real scenario folder, same interface as Opv2vScenario; frames in REP-103."""

    frame_tick_ns = FRAME_PERIOD_NS  # V2V4Real ids are consecutive 10 Hz frames

    def __init__(self, scenario_dir: str | Path, *, left_handed: bool = False) -> None:
        super().__init__(scenario_dir)
        self.left_handed = left_handed

    def _pose(self, doc: YamlDoc, value: Any, where: str) -> F64:
        if isinstance(value, list) and len(value) == 4:
            t = doc.matrix(value, 4, 4, where)
        elif isinstance(value, list) and len(value) == 6:
            t = carla_pose_to_matrix(doc.vec(value, 6, where))
        else:
            raise doc.fail(where, f"expected a 4x4 matrix or a 6-value pose, got {value!r}")
        r = t[:3, :3]
        if not (
            np.allclose(r.T @ r, np.eye(3), atol=1e-3)
            and np.isclose(np.linalg.det(r), 1.0, atol=1e-3)
        ):
            raise doc.fail(where, "rotation part is not orthonormal with det +1")
        if not np.allclose(t[3], [0.0, 0.0, 0.0, 1.0]):
            raise doc.fail(where, "last row must be [0, 0, 0, 1]")
        return carla_matrix_to_rep103(t) if self.left_handed else t

    def _points_to_rep103(self, cloud: PointCloud) -> PointCloud:
        if not self.left_handed:
            return cloud
        return super()._points_to_rep103(cloud)

    def _parse_frame(self, doc: YamlDoc, cav_id: str, frame_index: int) -> CavFrame:
        fid = lidar_frame_id(cav_id)
        lidar_pose = self._pose(doc, doc.get(doc.data, "lidar_pose", ""), "lidar_pose")
        ego = {
            k: self._pose(doc, doc.data[k], k) if k in doc.data else lidar_pose
            for k in ("true_ego_pos", "predicted_ego_pos")
        }
        objs = parse_vehicles(doc, doc.get(doc.data, "vehicles", ""))
        boxes = carla_vehicles_to_boxes(objs.vehicles)  # mirrored: y -> -y, yaw -> -yaw
        if not self.left_handed:
            boxes[:, 1] *= -1.0
            boxes[:, 6] = wrap_angle(-boxes[:, 6])
        in_lidar = Boxes3D(boxes, fid, objs.ids, objs.labels)
        speed = (
            doc.num(doc.data["ego_speed"], "ego_speed") / KMH_PER_MS
            if "ego_speed" in doc.data
            else float("nan")
        )
        points = self._points(cav_id, frame_index, fid)
        if not np.isfinite(lidar_pose).all():
            raise DataFormatError(f"{doc.path}: lidar_pose has non-finite values")
        return CavFrame(
            cav_id=cav_id,
            frame_index=frame_index,
            stamp_ns=self.stamp_ns(frame_index),
            lidar_pose=lidar_pose,
            points=points,
            objects=in_lidar.transformed(lidar_pose, "map"),
            true_ego_pose=ego["true_ego_pos"],
            noisy_ego_pose=ego["predicted_ego_pos"],
            ego_speed=speed,
            road=None,
            vehicles=None,
            object_speeds=objs.speeds_kmh / KMH_PER_MS,
        )
