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
from gevbev_core.data.types import Boxes3D, CavFrame, PointCloud, ScenarioFrame
from gevbev_core.errors import DataFormatError
from gevbev_ros.bridge.bag_qos import from_bag_qos
from gevbev_ros.bridge.boxes import from_box_array
from gevbev_ros.bridge.geometry import matrix_from_pose, matrix_from_transform, ns_from_time
from gevbev_ros.bridge.grid import occupancy_grid_to_raster
from gevbev_ros.bridge.msgtypes import default_qos, message_class
from gevbev_ros.bridge.pointcloud import from_pointcloud2
from gevbev_ros.convert import TfTree, convert, scenario_epoch_ns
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
    once = {"/gt/road": 1, "/tf_static": 1}
    for cav in CAVS:
        per_frame += [f"/cav_{cav}/lidar/points", f"/cav_{cav}/pose", f"/cav_{cav}/gt/objects"]
    assert counts == Counter({**{t: FRAMES for t in per_frame}, **once})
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


def test_tf_tree_static_mount_and_dynamic_base_link_compose_to_the_lidar_pose(
    scenario: Path, bag: Path
) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    (mcap_file,) = bag.glob("*.mcap")
    static: list[tuple[int, object]] = []
    dynamic: list[object] = []
    poses: dict[str, list[np.ndarray]] = {}
    with mcap_file.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, msg in reader.iter_decoded_messages():
            if channel.topic == "/tf_static":
                static.append((message.log_time, msg))
            elif channel.topic == "/tf":
                dynamic.append(msg)
            elif channel.topic.endswith("/pose"):
                poses.setdefault(channel.topic.split("/")[1], []).append(
                    matrix_from_pose(msg.pose)
                )
    # written once, at the bag's start, every CAV's mount: base_link -> lidar
    assert len(static) == 1 and static[0][0] == scenario_epoch_ns(scenario.name)
    mounts = {t.child_frame_id: t for t in static[0][1].transforms}  # type: ignore[attr-defined]
    assert set(mounts) == {f"cav_{c}/lidar" for c in CAVS}
    for cav in CAVS:
        assert mounts[f"cav_{cav}/lidar"].header.frame_id == f"cav_{cav}/base_link"
        # the fixture's vehicle pose is the LiDAR pose lowered by 1.9 m
        np.testing.assert_allclose(
            matrix_from_transform(mounts[f"cav_{cav}/lidar"]), _pose_z(1.9), atol=1e-9
        )
    reader_scn = Opv2vScenario(scenario)
    assert len(dynamic) == FRAMES
    for k, (index, msg) in enumerate(zip(reader_scn.frame_indices, dynamic, strict=True)):
        expected = {c.cav_id: c for c in reader_scn.read_frame(index).cavs}
        by_child = {t.child_frame_id: t for t in msg.transforms}  # type: ignore[attr-defined]
        assert set(by_child) == {f"cav_{c}/base_link" for c in CAVS}  # no lidar on /tf
        for cav in CAVS:
            base = by_child[f"cav_{cav}/base_link"]
            assert base.header.frame_id == "map"
            t_map_lidar = matrix_from_transform(base) @ matrix_from_transform(
                mounts[f"cav_{cav}/lidar"]
            )
            np.testing.assert_allclose(t_map_lidar, expected[cav].lidar_pose, atol=1e-6)
            np.testing.assert_allclose(t_map_lidar, poses[f"cav_{cav}"][k], atol=1e-6)
            np.testing.assert_allclose(
                matrix_from_transform(base), expected[cav].true_ego_pose, atol=1e-6
            )


def _pose_z(z: float) -> np.ndarray:
    t = np.eye(4)
    t[2, 3] = z
    return t


def _expected_qos(topic: str) -> dict[str, object]:
    """The profile our publishers offer (bridge/msgtypes.py), as rosbag2 v9 writes it."""
    if topic.endswith("/lidar/points"):
        policy = ("keep_last", 5, "best_effort", "volatile")
    elif topic in ("/tf_static", "/gt/road"):
        policy = ("keep_last", 1, "reliable", "transient_local")
    else:
        policy = ("keep_last", 100 if topic == "/tf" else 10, "reliable", "volatile")
    zero = {"sec": 0, "nsec": 0}
    return dict(
        zip(("history", "depth", "reliability", "durability"), policy, strict=True),
        deadline=zero,
        lifespan=zero,
        liveliness="system_default",
        liveliness_lease_duration=zero,
        avoid_ros_namespace_conventions=False,
    )


def test_offered_qos_profiles_in_metadata_and_mcap_channels(bag: Path) -> None:
    import yaml
    from mcap.reader import make_reader

    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9
    in_yaml = {
        t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"]
        for t in meta["topics_with_message_count"]
    }
    assert "/tf_static" in in_yaml and "/gt/road" in in_yaml
    for topic, profiles in in_yaml.items():
        assert profiles == [_expected_qos(topic)], topic
    (mcap_file,) = bag.glob("*.mcap")
    with mcap_file.open("rb") as f:
        channels = make_reader(f).get_summary().channels.values()  # type: ignore[union-attr]
        in_mcap = {c.topic: yaml.safe_load(c.metadata["offered_qos_profiles"]) for c in channels}
    assert in_mcap == in_yaml
    with Reader(bag) as r:  # rosbags reads them back as the profiles bag_play offers
        for conn in r.connections:
            (qos,) = conn.ext.offered_qos_profiles  # type: ignore[attr-defined]
            assert from_bag_qos(qos) == default_qos(conn.msgtype, conn.topic), conn.topic


def _cav(cav_id: str, lidar_pose: np.ndarray, vehicle_pose: np.ndarray) -> CavFrame:
    return CavFrame(
        cav_id=cav_id,
        frame_index=0,
        stamp_ns=0,
        lidar_pose=lidar_pose,
        points=PointCloud(
            np.zeros((1, 3), np.float32), np.zeros(1, np.float32), f"cav_{cav_id}/lidar"
        ),
        objects=Boxes3D.empty("map"),
        true_ego_pose=vehicle_pose,
        noisy_ego_pose=vehicle_pose,
        ego_speed=0.0,
    )


def test_tf_tree_late_cav_rotated_mount_and_a_mount_that_moves() -> None:
    from scipy.spatial.transform import Rotation

    mount = np.eye(4)  # LiDAR 0.5 m behind, 1.9 m up, pitched 2 deg, yawed 1 deg
    mount[:3, :3] = Rotation.from_euler("zyx", [1.0, 2.0, 0.0], degrees=True).as_matrix()
    mount[:3, 3] = [-0.5, 0.0, 1.9]
    vehicle = [np.eye(4) for _ in range(3)]
    for k, v in enumerate(vehicle):
        v[:3, :3] = Rotation.from_euler("z", 0.3 * k).as_matrix()
        v[:3, 3] = [10.0 * k, -3.0, 0.2]
    lidar_b = [v @ mount for v in vehicle]
    lidar_b[2] = lidar_b[2].copy()
    lidar_b[2][0, 3] += 0.05  # the recorded LiDAR pose 5 cm off the rigid mount in frame 2
    tree = TfTree()
    out = []
    for k in range(3):
        cavs = [_cav("7", vehicle[k] @ _pose_z(1.7), vehicle[k])]
        if k >= 1:  # CAV 9 joins at frame 1
            cavs.append(_cav("9", lidar_b[k], vehicle[k]))
        frame = ScenarioFrame("s", k, k, tuple(cavs))
        out.append(list(tree.messages(frame, 1_000 + k)))
    topics = [[topic for topic, _ in msgs] for msgs in out]
    assert topics == [["/tf_static", "/tf"], ["/tf_static", "/tf"], ["/tf"]]
    # the second /tf_static repeats CAV 7's mount (depth-1 transient local: the last one counts)
    static = {t.child_frame_id: t for t in out[1][0][1].transforms}
    assert set(static) == {"cav_7/lidar", "cav_9/lidar"}
    assert static["cav_7/lidar"].header.stamp.nanosec == 1_000
    np.testing.assert_allclose(matrix_from_transform(static["cav_9/lidar"]), mount, atol=1e-9)
    for k in (1, 2):
        (base,) = [t for t in out[k][-1][1].transforms if t.child_frame_id == "cav_9/base_link"]
        np.testing.assert_allclose(
            matrix_from_transform(base) @ matrix_from_transform(static["cav_9/lidar"]),
            lidar_b[k],
            atol=1e-6,
        )
    metres, degrees = tree.offsets["9"]
    assert metres == pytest.approx(0.05, abs=1e-9) and degrees < 1e-6
    assert max(tree.offsets["7"]) < 1e-9
