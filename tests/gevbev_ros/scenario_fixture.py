"""A small OPV2V-format scenario written with our writer from random but valid CavFrames."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gevbev_core.data.opv2v import write_cav_frame, write_hd_map
from gevbev_core.data.types import BevRaster, Boxes3D, CavFrame, GridSpec, PointCloud


def _pose(x: float, y: float, yaw: float, z: float = 1.9) -> np.ndarray:
    t = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:3, 3] = [x, y, z]
    return t


def write_scenario(
    root: Path, *, cavs: tuple[str, ...] = ("641", "650"), frames: int = 3, points: int = 3000
) -> Path:
    """<root>/2021_08_18_19_48_05 with `frames` frames (ids 68, 70, ...) for each CAV."""
    rng = np.random.default_rng(11)
    scenario = root / "2021_08_18_19_48_05"
    grid = GridSpec.centered(50.0, 0.2)
    for k in range(frames):
        index = 68 + 2 * k
        for j, cav in enumerate(cavs):
            n = points + 17 * j
            xyz = rng.uniform(-40, 40, (n, 3)).astype(np.float32)
            xyz[:, 2] = rng.uniform(-1.9, 1.0, n)
            boxes = Boxes3D(
                np.column_stack(
                    [
                        rng.uniform(-30, 30, (4, 2)) + np.array([100.0, -50.0]),
                        np.full(4, 0.8),
                        np.full(4, 4.5),
                        np.full(4, 1.9),
                        np.full(4, 1.5),
                        rng.uniform(-np.pi, np.pi, 4),
                    ]
                ),
                "map",
                np.array([100, 101, 102 + j, 200 + k], np.int64),
                np.array([0, 1, 2, 3], np.uint8),
            )
            pose = _pose(100.0 + 10 * j + k, -50.0 + 3 * j, 0.3 * j + 0.05 * k)
            frame = CavFrame(
                cav_id=cav,
                frame_index=index,
                stamp_ns=0,
                lidar_pose=pose,
                points=PointCloud(
                    xyz, rng.integers(0, 256, n).astype(np.float32) / 255, f"cav_{cav}/lidar"
                ),
                objects=boxes,
                true_ego_pose=pose @ _pose(0, 0, 0, -1.9),
                noisy_ego_pose=pose @ _pose(0.3, -0.2, 0.004, -1.9),
                ego_speed=8.0 + j,
                road=BevRaster(rng.random((500, 500)) < 0.3, grid, f"cav_{cav}/lidar"),
                vehicles=BevRaster(rng.random((500, 500)) < 0.05, grid, f"cav_{cav}/lidar"),
                object_speeds=np.full(4, 5.0),
            )
            write_cav_frame(scenario, frame)
    hd = GridSpec(0.2, 1000, 800, 0.0, -120.0)
    write_hd_map(scenario, BevRaster(rng.random((800, 1000)) < 0.4, hd, "map"))
    return scenario
