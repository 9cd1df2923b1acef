"""bag_play replays a rosbag2 MCAP directory over DDS: every message, in order, byte-exact."""

from __future__ import annotations

import hashlib
import json
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from gevbev_ros.bridge.typestore import typestore
from gevbev_ros.bridge.wire import pad_cdr

LISTENER = str(Path(__file__).with_name("bag_listener.py"))
CLOUD = "sensor_msgs/msg/PointCloud2"
BOXES = "gevbev_msgs/msg/BoxArray"


def _write_bag(path: Path, frames: int = 8, points: int = 60_000) -> None:
    store = typestore()
    pc2 = store.types[CLOUD]
    field = store.types["sensor_msgs/msg/PointField"]
    header = store.types["std_msgs/msg/Header"]
    stamp = store.types["builtin_interfaces/msg/Time"]
    boxes = store.types[BOXES]
    rng = np.random.default_rng(0)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        c_cloud = writer.add_connection("/cav_1/lidar/points", CLOUD, typestore=store)
        c_boxes = writer.add_connection("/gt/objects", BOXES, typestore=store)
        for i in range(frames):
            t_ns = 1_000_000_000 + i * 100_000_000
            hdr = header(stamp=stamp(sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id="cav_1")
            data = rng.normal(0, 20, (points, 4)).astype(np.float32)
            cloud = pc2(
                header=hdr,
                height=1,
                width=points,
                fields=[
                    field(name=n, offset=4 * k, datatype=7, count=1) for k, n in enumerate("xyz")
                ]
                + [field(name="intensity", offset=12, datatype=7, count=1)],
                is_bigendian=False,
                point_step=16,
                row_step=16 * points,
                data=data.view(np.uint8).ravel(),
                is_dense=True,
            )
            writer.write(c_cloud, t_ns, store.serialize_cdr(cloud, CLOUD))
            box = boxes(
                header=hdr,
                centers=rng.normal(0, 9, 6).astype(np.float32),
                sizes=np.ones(6, np.float32),
                yaws=np.zeros(2, np.float32),
                scores=np.ones(2, np.float32),
                ids=np.array([i, i + 1], np.int32),
                labels=np.zeros(2, np.uint8),
            )
            writer.write(c_boxes, t_ns + 1, store.serialize_cdr(box, BOXES))


def _recorded(path: Path) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    with Reader(path) as reader:
        for conn, _, raw in reader.messages():
            out.setdefault(conn.topic, []).append(hashlib.sha256(pad_cdr(raw)).hexdigest())
    return out


@pytest.mark.ros
def test_bag_play_delivers_every_message_in_order(spawn, tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    _write_bag(bag)
    recorded = _recorded(bag)
    specs = [f"/cav_1/lidar/points={CLOUD}=8", f"/gt/objects={BOXES}=8"]
    listener = spawn(LISTENER, str(tmp_path / "got.json"), "60", *specs)
    assert listener.stdout.readline().strip() == "listening"
    player = spawn(
        "-m", "gevbev_ros.nodes.bag_play", str(bag), "--rate", "4", "--wait-subscribers", "20"
    )
    out, _ = player.communicate(timeout=90)
    assert player.returncode == 0, out
    assert "bag_play: done, 16 messages" in out
    listener.communicate(timeout=60)
    got: dict[str, list[str]] = {}
    for topic, digest in json.loads((tmp_path / "got.json").read_text())["received"]:
        got.setdefault(topic, []).append(digest)
    assert got == recorded


def test_bag_play_rejects_a_directory_without_metadata(spawn, tmp_path: Path) -> None:
    player = spawn("-m", "gevbev_ros.nodes.bag_play", str(tmp_path))
    out, _ = player.communicate(timeout=30)
    assert player.returncode == 2
    assert "not a rosbag2 directory (no metadata.yaml)" in out


SAMPLE = Path(__file__).resolve().parents[2] / "bags" / "sample"


@pytest.mark.ros
def test_sample_bag_replays_completely_in_order(spawn, tmp_path: Path) -> None:
    recorded = _recorded(SAMPLE)
    with Reader(SAMPLE) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
    chosen = sorted(t for t in types if t.endswith(("/lidar/points", "/pose")))
    chosen += ["/gt/objects", "/gt/road"]
    specs = [f"{t}={types[t]}={len(recorded[t])}" for t in chosen]
    listener = spawn(LISTENER, str(tmp_path / "got.json"), "60", *specs)
    assert listener.stdout.readline().strip() == "listening"
    player = spawn(
        "-m",
        "gevbev_ros.nodes.bag_play",
        str(SAMPLE),
        "--rate",
        "2",
        "--wait-subscribers",
        "20",
        "--topics",
        *chosen,
    )
    out, _ = player.communicate(timeout=90)
    assert player.returncode == 0, out
    listener.communicate(timeout=60)
    got: dict[str, list[str]] = {}
    for topic, digest in json.loads((tmp_path / "got.json").read_text())["received"]:
        got.setdefault(topic, []).append(digest)
    assert got == {t: recorded[t] for t in chosen}


@pytest.mark.ros
def test_lockstep_waits_for_a_slow_node_and_counts_a_stall(spawn, tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    _write_bag(bag, frames=5, points=2_000)
    node = spawn(
        str(Path(__file__).with_name("slow_node.py")), str(tmp_path / "got.json"), "0.4", "5"
    )
    assert node.stdout.readline().strip() == "listening"
    player = spawn(
        "-m", "gevbev_ros.nodes.bag_play", str(bag), "--wait-subscribers", "20",
        "--lockstep", "/cav_1/done", "--lockstep-timeout", "30",
    )  # fmt: skip
    out, _ = player.communicate(timeout=120)
    assert player.returncode == 0, out
    assert "bag_play: done, 10 messages" in out and "0 lockstep stalls" in out
    node.communicate(timeout=60)
    got = json.loads((tmp_path / "got.json").read_text())
    # 5 frames at 10 Hz, 0.4 s each: timed replay would queue them; paced, one at a time
    assert got["stamps"] == [1_000_000_000 + i * 100_000_000 for i in range(5)]
    assert got["backlog"] == 1
    # nobody answers on a topic: each frame waits out the timeout, counted, and goes on
    stuck = spawn(
        "-m", "gevbev_ros.nodes.bag_play", str(bag), "--lockstep", "/nobody=2",
        "--lockstep-timeout", "0.5", "--topics", "/gt/objects",
    )  # fmt: skip
    out, _ = stuck.communicate(timeout=90)
    assert stuck.returncode == 0 and "5 lockstep stalls" in out, out


@pytest.mark.ros
def test_a_stepped_player_exits_when_its_stdin_closes_not_after_its_last_frame(
    spawn, tmp_path: Path
) -> None:
    """Its leaving the domain would load every process while the last frame is answered."""
    bag = tmp_path / "bag"
    _write_bag(bag, frames=3, points=100)
    player = spawn(
        "-m", "gevbev_ros.nodes.bag_play", str(bag), "--lockstep", "/nobody",
        "--lockstep-timeout", "0.2", "--topics", "/gt/objects", "--step-stdin", "--quiet",
        stdin=subprocess.PIPE,
    )  # fmt: skip
    lines: list[str] = []
    for _ in range(3):
        player.stdin.write("next\n")
        player.stdin.flush()
    while not lines or not lines[-1].startswith("bag_play: done"):
        line = player.stdout.readline()
        assert line, "\n".join(lines)
        lines.append(line.strip())
    assert sum(x.startswith("bag_play: frame done") for x in lines) == 3, lines
    time.sleep(1.0)
    assert player.poll() is None, "exited before its stdin closed"
    player.stdin.close()
    assert player.wait(15) == 0


@pytest.mark.ros
def test_bag_play_offers_the_recorded_qos_and_latches_tf_static(spawn, tmp_path: Path) -> None:
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from gevbev_ros.bridge.bag_qos import offered_qos, to_bag_qos

    store, bag, tf = typestore(), tmp_path / "bag", "tf2_msgs/msg/TFMessage"
    types = store.types
    stamp = types["builtin_interfaces/msg/Time"](sec=1, nanosec=0)
    mount = types["geometry_msgs/msg/TransformStamped"](
        header=types["std_msgs/msg/Header"](stamp=stamp, frame_id="cav_1/base_link"),
        child_frame_id="cav_1/lidar",
        transform=types["geometry_msgs/msg/Transform"](
            translation=types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=1.9),
            rotation=types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
        ),
    )
    boxes = types[BOXES](
        header=types["std_msgs/msg/Header"](stamp=stamp, frame_id="map"),
        centers=np.zeros(3, np.float32), sizes=np.ones(3, np.float32),
        yaws=np.zeros(1, np.float32), scores=np.ones(1, np.float32),
        ids=np.zeros(1, np.int32), labels=np.zeros(1, np.uint8),
    )  # fmt: skip
    # /gt/objects recorded as offered transient local, depth 3: not what default_qos gives it
    latched3 = QoSProfile(
        depth=3,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        c_tf = writer.add_connection(
            "/tf_static", tf, typestore=store, offered_qos_profiles=offered_qos(tf, "/tf_static")
        )
        c_boxes = writer.add_connection(
            "/gt/objects", BOXES, typestore=store, offered_qos_profiles=[to_bag_qos(latched3)]
        )
        writer.write(c_tf, 10**9, store.serialize_cdr(types[tf](transforms=[mount]), tf))
        writer.write(c_boxes, 10**9 + 1, store.serialize_cdr(boxes, BOXES))
        writer.write(c_boxes, 31 * 10**9, store.serialize_cdr(boxes, BOXES))  # keeps it alive
    early = spawn(LISTENER, str(tmp_path / "early.json"), "60", f"/gt/objects={BOXES}=1")
    assert early.stdout.readline().strip() == "listening"
    player = spawn(
        "-m", "gevbev_ros.nodes.bag_play", str(bag), "--wait-subscribers", "20",
        "--wait-topics", "/gt/objects", "--quiet",
    )  # fmt: skip
    early.communicate(timeout=60)  # /gt/objects came, so /tf_static went out before it
    got = json.loads((tmp_path / "early.json").read_text())
    assert len(got["received"]) == 1
    assert got["offered"]["/gt/objects"] == [["RELIABLE", "TRANSIENT_LOCAL"]]
    late = spawn(LISTENER, str(tmp_path / "late.json"), "20", f"/tf_static={tf}=1")
    late.communicate(timeout=60)
    assert player.poll() is None, "bag_play ended before the late subscriber joined"
    got = json.loads((tmp_path / "late.json").read_text())
    with Reader(bag) as reader:
        (recorded,) = [raw for c, _, raw in reader.messages() if c.topic == "/tf_static"]
    assert [digest for _, digest in got["received"]] == [
        hashlib.sha256(pad_cdr(recorded)).hexdigest()
    ]
    assert got["offered"]["/tf_static"] == [["RELIABLE", "TRANSIENT_LOCAL"]]
    player.kill()
