"""V2V4Real reader: 4x4 lidar poses, LiDAR-frame boxes moved to the world, hand-written files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from gevbev_core.data.types import LABEL_CAR, LABEL_TRUCK, lidar_frame_id
from gevbev_core.data.v2v4real import V2v4RealScenario
from gevbev_core.errors import DataFormatError

# lidar -> world: yaw +90 deg, translation (100, 50, 1.5); two objects in the LiDAR frame.
FRAME_YAML = """lidar_pose:
- - 0.0
  - -1.0
  - 0.0
  - 100.0
- - 1.0
  - 0.0
  - 0.0
  - 50.0
- - 0.0
  - 0.0
  - 1.0
  - 1.5
- - 0.0
  - 0.0
  - 0.0
  - 1.0
vehicles:
  3:
    angle:
    - 0.0
    - 30.0
    - 0.0
    center:
    - 0.0
    - 0.0
    - 0.0
    extent:
    - 2.0
    - 1.0
    - 0.8
    location:
    - 10.0
    - 2.0
    - -0.9
    obj_type: Pickup Truck
  11:
    angle:
    - 0.0
    - -90.0
    - 0.0
    center:
    - 0.0
    - 0.0
    - 0.5
    extent:
    - 2.3
    - 0.95
    - 0.78
    location:
    - -5.0
    - 0.0
    - -1.5
    obj_type: Car
"""

PCD = """VERSION 0.7
FIELDS x y z intensity
SIZE 4 4 4 4
TYPE F F F F
COUNT 1 1 1 1
WIDTH 2
HEIGHT 1
VIEWPOINT 0 0 0 1 0 0 0
POINTS 2
DATA ascii
1 2 3 0.5
-4 5 -6 0.25
"""


def _scenario(root: Path, yaml_text: str = FRAME_YAML) -> Path:
    s = root / "testoutput_CAV_data_2022-03-15-09-54-40_0"
    for cav in ("0", "1"):
        d = s / cav
        d.mkdir(parents=True)
        for ts in ("000000", "000001"):
            (d / f"{ts}.yaml").write_text(yaml_text)
            (d / f"{ts}.pcd").write_text(PCD)
    return s


def _by_id(data: np.ndarray, ids: np.ndarray) -> dict[int, np.ndarray]:
    return {int(i): row for i, row in zip(ids, data, strict=True)}


def test_hand_written_frame_right_handed(tmp_path: Path) -> None:
    sc = V2v4RealScenario(_scenario(tmp_path))
    assert sc.cav_ids == ("0", "1") and sc.frame_indices == (0, 1)
    f = sc.read_cav_frame("1", 1)
    assert f.stamp_ns == 100_000_000
    np.testing.assert_allclose(f.lidar_pose[:3, 3], [100, 50, 1.5])
    np.testing.assert_array_equal(f.true_ego_pose, f.lidar_pose)  # no ego pose in the file
    np.testing.assert_array_equal(f.points.xyz, [[1, 2, 3], [-4, 5, -6]])  # not mirrored
    np.testing.assert_allclose(f.points.intensity, [0.5, 0.25])
    assert f.points.frame_id == lidar_frame_id("1")
    assert math.isnan(f.ego_speed) and f.road is None and f.vehicles is None
    assert f.objects.frame_id == "map"
    boxes = _by_id(f.objects.data, f.objects.ids)
    # LiDAR (10, 2, -0.9) yaw 30 -> rotate by +90: (-2, 10) + (100, 50, 1.5) -> yaw 120
    np.testing.assert_allclose(
        boxes[3], [98, 60, 0.6, 4.0, 2.0, 1.6, math.radians(120)], atol=1e-12
    )
    # centre = location + center: (-5, 0, -1.0) -> (100, 45, 0.5), yaw -90 + 90 = 0
    np.testing.assert_allclose(boxes[11], [100, 45, 0.5, 4.6, 1.9, 1.56, 0.0], atol=1e-12)
    labels = dict(zip(f.objects.ids.tolist(), f.objects.labels.tolist(), strict=True))
    assert labels == {3: LABEL_TRUCK, 11: LABEL_CAR}
    assert f.object_speeds is not None and np.isnan(f.object_speeds).all()


def test_left_handed_option_mirrors_everything(tmp_path: Path) -> None:
    f = V2v4RealScenario(_scenario(tmp_path), left_handed=True).read_cav_frame("0", 0)
    np.testing.assert_allclose(f.lidar_pose[:3, 3], [100, -50, 1.5])
    assert math.degrees(math.atan2(f.lidar_pose[1, 0], f.lidar_pose[0, 0])) == pytest.approx(-90)
    np.testing.assert_array_equal(f.points.xyz, [[1, -2, 3], [-4, -5, -6]])
    boxes = _by_id(f.objects.data, f.objects.ids)
    np.testing.assert_allclose(
        boxes[3], [98, -60, 0.6, 4.0, 2.0, 1.6, math.radians(-120)], atol=1e-12
    )


def test_scenario_frame_and_ego_speed(tmp_path: Path) -> None:
    s = _scenario(tmp_path, FRAME_YAML + "ego_speed: 36.0\n")
    fr = V2v4RealScenario(s).read_frame(0)
    assert [c.cav_id for c in fr.cavs] == ["0", "1"]
    assert fr.ego.ego_speed == pytest.approx(10.0)


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (lambda t: t.replace("  - -1.0\n", "  - -2.0\n", 1), "not orthonormal"),
        (lambda t: t.replace("- - 0.0\n  - 0.0\n  - 0.0\n  - 1.0\n", ""), "4x4 matrix"),
        (lambda t: t.replace("    - 0.95\n", "    - wide\n"), "vehicles.11.extent[1]"),
        (lambda t: t.replace("lidar_pose:", "pose:"), "lidar_pose: missing key"),
    ],
)
def test_bad_files(tmp_path: Path, edit, needle: str) -> None:  # type: ignore[no-untyped-def]
    s = _scenario(tmp_path, edit(FRAME_YAML))
    with pytest.raises(DataFormatError) as e:
        V2v4RealScenario(s).read_cav_frame("0", 0)
    assert "000000.yaml" in str(e.value) and needle in str(e.value)
