"""OPV2V scenario -> rosbag2 MCAP: read back independently (mcap), round trip, failures."""

from __future__ import annotations

import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from rclpy.serialization import deserialize_message
from rosbags.rosbag2 import Reader

from gevbev_core.data.opv2v import Opv2vScenario
from gevbev_core.errors import DataFormatError
from gevbev_ros.bridge.boxes import from_box_array
from gevbev_ros.bridge.geometry import matrix_from_pose, ns_from_time
from gevbev_ros.bridge.grid import occupancy_grid_to_raster
from gevbev_ros.bridge.msgtypes import message_class
from gevbev_ros.bridge.pointcloud import from_pointcloud2
from gevbev_ros.convert import convert, scenario_epoch_ns
from tests.gevbev_ros.scenario_fixture import write_scenario

CAVS = ("641", "650")
FRAMES = 3


@pytest.fixture(scope="module")
def scenario(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_scenario(tmp_path_factory.mktemp("opv2v"), cavs=CAVS, frames=FRAMES)


@pytest.fixture(scope="module")
def bag(scenario: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bags") / "sample"
    report = convert(scenario, out, progress=False)
    assert report.frames == FRAMES and not report.skipped
    return out


def _pcd_point_count(path: Path) -> int:
    for line in path.read_text().splitlines():
        if line.startswith("POINTS"):
            return int(line.split()[1])
    raise AssertionError(f"{path}: no POINTS line")


def test_independent_mcap_reader_decodes_topics_counts_and_points(
    scenario: Path, bag: Path
) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    (mcap_file,) = bag.glob("*.mcap")
    counts: Counter[str] = Counter()
    widths: dict[str, list[int]] = {}
    with mcap_file.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, msg in reader.iter_decoded_messages():
            counts[channel.topic] += 1
            if channel.topic.endswith("/lidar/points"):
                widths.setdefault(channel.topic, []).append(msg.width * msg.height)
    per_frame = ["/clock", "/tf", "/gt/objects", "/gt/objects/markers"]
    for cav in CAVS:
        per_frame += [f"/cav_{cav}/lidar/points", f"/cav_{cav}/pose", f"/cav_{cav}/gt/objects"]
    assert counts == Counter({**{t: FRAMES for t in per_frame}, "/gt/road": 1})
    for cav in CAVS:
        pcds = sorted((scenario / cav).glob("*.pcd"))
        assert widths[f"/cav_{cav}/lidar/points"] == [_pcd_point_count(p) for p in pcds]


def test_bag_round_trip_equals_the_reader(scenario: Path, bag: Path) -> None:
    reader_scn = Opv2vScenario(scenario)
    epoch = scenario_epoch_ns(scenario.name)
    msgs: dict[str, list[tuple[int, object]]] = {}
    with Reader(bag) as r:
        for conn, stamp, raw in r.messages():
            msgs.setdefault(conn.topic, []).append(
                (stamp, deserialize_message(raw, message_class(conn.msgtype)))
            )
    for k, index in enumerate(reader_scn.frame_indices):
        expected = reader_scn.read_frame(index)
        stamp = epoch + reader_scn.stamp_ns(index)
        for cav in expected.cavs:
            t_cloud, cloud_msg = msgs[f"/cav_{cav.cav_id}/lidar/points"][k]
            assert t_cloud == stamp == ns_from_time(cloud_msg.header.stamp)
            cloud = from_pointcloud2(cloud_msg)
            assert cloud.frame_id == cav.points.frame_id == f"cav_{cav.cav_id}/lidar"
            np.testing.assert_array_equal(cloud.xyz, cav.points.xyz)
            np.testing.assert_allclose(cloud.intensity, cav.points.intensity, atol=1 / 255)
            _, pose_msg = msgs[f"/cav_{cav.cav_id}/pose"][k]
            assert pose_msg.header.frame_id == "map"
            np.testing.assert_allclose(matrix_from_pose(pose_msg.pose), cav.lidar_pose, atol=1e-9)
            _, box_msg = msgs[f"/cav_{cav.cav_id}/gt/objects"][k]
            boxes, scores = from_box_array(box_msg)
            np.testing.assert_allclose(boxes.data, cav.objects.data, atol=1e-4)
            np.testing.assert_array_equal(boxes.ids, cav.objects.ids)
            np.testing.assert_array_equal(boxes.labels, cav.objects.labels)
            assert boxes.frame_id == "map" and np.all(scores == 1)
    _, road_msg = msgs["/gt/road"][0]
    road = occupancy_grid_to_raster(road_msg)
    hd = reader_scn.hd_map()
    assert hd is not None and road.grid == hd.grid
    np.testing.assert_array_equal(road.mask, hd.mask)


def test_corrupt_frame_names_the_file_and_leaves_no_bag(scenario: Path, tmp_path: Path) -> None:
    broken = tmp_path / scenario.name
    subprocess.run(["cp", "-r", str(scenario), str(broken)], check=True)
    pcd = broken / "650" / "000070.pcd"
    pcd.write_text(pcd.read_text()[:5000])  # truncated
    out = tmp_path / "bags" / "broken"
    with pytest.raises(DataFormatError, match=r"000070\.pcd"):
        convert(broken, out, progress=False)
    assert not out.exists()
    assert not list((tmp_path / "bags").iterdir())  # no half-written temp bag either
    report = convert(broken, out, skip_bad=True, progress=False)
    assert report.frames == FRAMES - 1
    assert [index for index, _ in report.skipped] == [70]
    assert (out / "metadata.yaml").is_file()


def test_cli_convert_reports_and_refuses_to_overwrite(scenario: Path, tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "gevbev_ros.cli", "convert", str(scenario), "--quiet"]
    out = tmp_path / "bag"
    done = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    assert f"{FRAMES} frames" in done.stdout and "frames/s" in done.stdout
    again = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True, check=False)
    assert again.returncode == 1
    assert "already exists" in again.stderr
