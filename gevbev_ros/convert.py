"""OPV2V / V2V4Real scenario folder -> rosbag2 directory (MCAP, schemas embedded, zstd chunks).

Topic table (README "Bag topics"):
  /cav_<id>/lidar/points  sensor_msgs/PointCloud2   x, y, z, intensity float32, cav_<id>/lidar
  /cav_<id>/pose          geometry_msgs/PoseStamped  LiDAR pose in "map"
  /cav_<id>/gt/objects    gevbev_msgs/BoxArray       vehicles this CAV's LiDAR hits, "map"
  /tf_static              tf2_msgs/TFMessage         cav_<id>/base_link -> cav_<id>/lidar (mount)
  /tf                     tf2_msgs/TFMessage         map -> cav_<id>/base_link
  /gt/objects             gevbev_msgs/BoxArray       all vehicles seen by any CAV, "map"
  /gt/objects/markers     visualization_msgs/MarkerArray  the same as RViz cubes
  /gt/road                nav_msgs/OccupancyGrid     HD-map road raster of the town, "map" (once)
  /clock                  rosgraph_msgs/Clock        the frame stamps
Every message is serialized once by rclpy and stored padded to 4 bytes, exactly the bytes that
cross DDS (gevbev_ros.bridge.wire). Stamps: 10 Hz from the frame ids, starting at the scenario
folder's date (OPV2V names like 2021_08_18_19_48_05) or at 2021-01-01 otherwise. Each topic
records the QoS profile our publishers offer on it (gevbev_ros.bridge.bag_qos): sensor data
for the clouds, transient local depth 1 for /gt/road and /tf_static, reliable otherwise.

TF tree (REP 105 names per vehicle): map -> cav_<id>/base_link -> cav_<id>/lidar. The datasets
record two poses per frame, the LiDAR's (lidar_pose) and the vehicle's (true_ego_pos); the
mount base_link -> lidar is taken from a CAV's first frame, inv(true_ego_pose) @ lidar_pose,
and written once on /tf_static (again, with every mount, when a CAV joins later: a
transient-local late joiner gets only the last message). map -> base_link on /tf is then
lidar_pose @ inv(mount), so map -> lidar composes to the recorded LiDAR pose exactly (the
frame of the clouds and of /cav_<id>/pose); ConvertReport.base_link_offset says how far that
base_link is from the recorded vehicle pose (0 for a rigid mount, as in the synthetic world).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np

from gevbev_core.data.carla import relative_transform
from gevbev_core.data.opv2v import Opv2vScenario
from gevbev_core.data.types import F64, Boxes3D, PointCloud, ScenarioFrame, base_link_frame_id
from gevbev_core.data.v2v4real import V2v4RealScenario
from gevbev_core.errors import DataFormatError

Format = Literal["opv2v", "v2v4real"]
DEFAULT_EPOCH_NS = int(datetime(2021, 1, 1, tzinfo=UTC).timestamp()) * 1_000_000_000


@dataclass
class ConvertReport:
    """What a conversion wrote and skipped."""

    bag: Path
    frames: int = 0
    messages: int = 0
    bytes: int = 0
    skipped: list[tuple[int, str]] = field(default_factory=list)
    seconds: float = 0.0  # whole conversion
    frame_seconds: float = 0.0  # the frame loop only (no imports, no bag set-up)
    points: dict[str, int] = field(default_factory=dict)
    # per CAV: the largest (metres, degrees) between map -> base_link as written and the
    # recorded vehicle pose (true_ego_pos) over the frames; (0, 0) for a rigid LiDAR mount
    base_link_offset: dict[str, tuple[float, float]] = field(default_factory=dict)


def open_scenario(path: Path, fmt: Format) -> Opv2vScenario:
    if fmt == "opv2v":
        return Opv2vScenario(path)
    if fmt == "v2v4real":
        return V2v4RealScenario(path)
    raise ValueError(f"unknown format {fmt!r}: use opv2v or v2v4real")


def scenario_epoch_ns(name: str) -> int:
    """Start time of a scenario from its OPV2V-style folder name, else 2021-01-01 UTC."""
    try:
        start = datetime.strptime(name[:19], "%Y_%m_%d_%H_%M_%S").replace(tzinfo=UTC)
    except ValueError:
        return DEFAULT_EPOCH_NS
    return int(start.timestamp()) * 1_000_000_000


def cav_topic(cav_id: str, leaf: str) -> str:
    return f"/cav_{cav_id}/{leaf}"


def _union_objects(frame: ScenarioFrame) -> Boxes3D:
    """Vehicles seen by any CAV, each once (by id; the first CAV's box wins)."""
    seen: set[int] = set()
    keep_rows, keep_ids, keep_labels = [], [], []
    for cav in frame.cavs:
        for row, vid, label in zip(
            cav.objects.data, cav.objects.ids, cav.objects.labels, strict=True
        ):
            if int(vid) in seen:
                continue
            seen.add(int(vid))
            keep_rows.append(row)
            keep_ids.append(vid)
            keep_labels.append(label)
    if not keep_rows:
        return Boxes3D.empty("map")
    return Boxes3D(
        np.array(keep_rows), "map", np.array(keep_ids, np.int64), np.array(keep_labels, np.uint8)
    )


class _BagSink:
    """rosbags Writer with one connection per topic, fed with rclpy messages."""

    def __init__(self, path: Path, compress: bool) -> None:
        from rosbags.rosbag2 import Writer
        from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin

        from gevbev_ros.bridge.typestore import typestore

        self.store = typestore()
        self.writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        if compress:
            self.writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self.writer.open()
        self.connections: dict[str, Any] = {}
        self.messages = 0
        self.bytes = 0

    def write(self, topic: str, msg: Any, stamp_ns: int) -> None:
        from gevbev_ros.bridge.bag_qos import offered_qos
        from gevbev_ros.bridge.wire import wire_bytes

        conn = self.connections.get(topic)
        if conn is None:
            msgtype = type(msg).__module__.split(".")[0] + "/msg/" + type(msg).__name__
            conn = self.writer.add_connection(
                topic,
                msgtype,
                typestore=self.store,
                offered_qos_profiles=offered_qos(msgtype, topic),
            )
            self.connections[topic] = conn
        data = wire_bytes(msg)
        self.writer.write(conn, stamp_ns, data)
        self.messages += 1
        self.bytes += len(data)

    def close(self) -> None:
        self.writer.close()

    def abort(self) -> None:
        """Close the files without finishing the bag (the caller deletes the directory)."""
        with contextlib.suppress(Exception):  # already failing; the directory goes anyway
            self.writer.abort()


_WORKER_SCENARIO: Opv2vScenario | None = None
_WORKER_CROP: float | None = None


def _worker_init(path: Path, fmt: Format, crop: float | None) -> None:
    global _WORKER_SCENARIO, _WORKER_CROP
    _WORKER_SCENARIO, _WORKER_CROP = open_scenario(path, fmt), crop


def _worker_read(index: int) -> ScenarioFrame:
    assert _WORKER_SCENARIO is not None
    frame = _WORKER_SCENARIO.read_frame(index)
    if _WORKER_CROP is None:
        return frame
    cavs = [dataclasses.replace(c, points=crop_points(c.points, _WORKER_CROP)) for c in frame.cavs]
    return dataclasses.replace(frame, cavs=tuple(cavs))


def read_ahead(
    path: Path, fmt: Format, indices: list[int], crop: float | None = None, lookahead: int = 2
) -> Iterator[tuple[int, ScenarioFrame | DataFormatError]]:
    """Frames read (and cropped to |x|, |y| <= crop) in a worker process, `lookahead` ahead of
    the consumer (bounded memory).

    Parsing the files (YAML, PCD) and writing the bag then run on two cores at once. A frame
    that cannot be read comes back as its DataFormatError, in order.
    """
    import multiprocessing
    from concurrent.futures import Future, ProcessPoolExecutor

    ctx = multiprocessing.get_context("fork")
    with ProcessPoolExecutor(1, ctx, initializer=_worker_init, initargs=(path, fmt, crop)) as pool:
        pending: list[tuple[int, Future[ScenarioFrame]]] = []
        queue = iter(indices)
        for index in queue:
            pending.append((index, pool.submit(_worker_read, index)))
            if len(pending) > lookahead:
                break
        while pending:
            index, future = pending.pop(0)
            nxt = next(queue, None)
            if nxt is not None:
                pending.append((nxt, pool.submit(_worker_read, nxt)))
            try:
                yield index, future.result()
            except DataFormatError as exc:
                yield index, exc


def crop_points(cloud: PointCloud, half_size: float) -> PointCloud:
    """Points with |x|, |y| <= half_size in their own (sensor) frame."""
    keep = np.all(np.abs(cloud.xyz[:, :2]) <= half_size, axis=1)
    return PointCloud(cloud.xyz[keep], cloud.intensity[keep], cloud.frame_id)


class TfTree:
    """The bag's TF messages: each CAV's mount on /tf_static, its base_link on /tf."""

    def __init__(self) -> None:
        self.mounts: dict[str, tuple[F64, int, str]] = {}  # cav -> (T_base_from_lidar, ns, lidar)
        self.offsets: dict[str, tuple[float, float]] = {}

    def messages(self, frame: ScenarioFrame, stamp_ns: int) -> Iterator[tuple[str, Any]]:
        """/tf_static (when a CAV is new: every mount so far) and /tf of one frame."""
        from tf2_msgs.msg import TFMessage

        from gevbev_ros.bridge.geometry import transform_stamped

        new = [cav for cav in frame.cavs if cav.cav_id not in self.mounts]
        for cav in new:
            mount = relative_transform(cav.lidar_pose, cav.true_ego_pose)
            self.mounts[cav.cav_id] = (mount, stamp_ns, cav.points.frame_id)
        if new:
            yield (
                "/tf_static",
                TFMessage(
                    transforms=[
                        transform_stamped(mount, stamp, base_link_frame_id(cav_id), lidar)
                        for cav_id, (mount, stamp, lidar) in sorted(self.mounts.items())
                    ]
                ),
            )
        transforms = []
        for cav in frame.cavs:
            mount, _, lidar = self.mounts[cav.cav_id]
            if cav.points.frame_id != lidar:
                raise DataFormatError(
                    f"CAV {cav.cav_id} frame {cav.frame_index}: points in "
                    f"{cav.points.frame_id!r}, its first frame had {lidar!r}"
                )
            t_map_from_base = cav.lidar_pose @ np.linalg.inv(mount)
            self._offset(cav.cav_id, t_map_from_base, cav.true_ego_pose)
            transforms.append(
                transform_stamped(t_map_from_base, stamp_ns, "map", base_link_frame_id(cav.cav_id))
            )
        yield "/tf", TFMessage(transforms=transforms)

    def _offset(self, cav_id: str, written: F64, recorded: F64) -> None:
        delta = relative_transform(written, recorded)
        metres = float(np.linalg.norm(delta[:3, 3]))
        cos = np.clip((np.trace(delta[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
        degrees = float(np.degrees(np.arccos(cos)))
        old = self.offsets.get(cav_id, (0.0, 0.0))
        self.offsets[cav_id] = (max(old[0], metres), max(old[1], degrees))


def _frame_messages(frame: ScenarioFrame, stamp_ns: int, tf: TfTree) -> Iterator[tuple[str, Any]]:
    from geometry_msgs.msg import PoseStamped

    from gevbev_ros.bridge.boxes import box_markers, to_box_array
    from gevbev_ros.bridge.geometry import header, pose_from_matrix
    from gevbev_ros.bridge.pointcloud import to_pointcloud2

    yield from tf.messages(frame, stamp_ns)
    for cav in frame.cavs:
        yield cav_topic(cav.cav_id, "lidar/points"), to_pointcloud2(cav.points, stamp_ns)
        yield (
            cav_topic(cav.cav_id, "pose"),
            PoseStamped(header=header(stamp_ns, "map"), pose=pose_from_matrix(cav.lidar_pose)),
        )
        yield cav_topic(cav.cav_id, "gt/objects"), to_box_array(cav.objects, stamp_ns)
    objects = _union_objects(frame)
    yield "/gt/objects", to_box_array(objects, stamp_ns)
    yield "/gt/objects/markers", box_markers(objects, stamp_ns, "gt", (0.1, 0.9, 0.2, 0.5))


def convert(
    scenario_dir: Path,
    out: Path,
    *,
    fmt: Format = "opv2v",
    skip_bad: bool = False,
    compress: bool = True,
    max_frames: int | None = None,
    crop: float | None = None,
    progress: bool = True,
) -> ConvertReport:
    """Write the bag directory `out` from a scenario folder; nothing is left at `out` on failure.

    The bag is written under a temporary sibling name and renamed when complete. A frame that
    cannot be read raises DataFormatError (naming the file) unless skip_bad, which skips it and
    records it in the report. crop: keep only points with |x|, |y| <= crop m (sensor frame).
    """
    from rosgraph_msgs.msg import Clock

    from gevbev_ros.bridge.geometry import time_from_ns
    from gevbev_ros.bridge.grid import raster_to_occupancy_grid

    scenario_dir, out = Path(scenario_dir), Path(out)
    if out.exists():
        raise FileExistsError(f"{out}: already exists; remove it or choose another --out")
    scenario = open_scenario(scenario_dir, fmt)
    epoch = scenario_epoch_ns(scenario.name)
    indices = list(scenario.frame_indices)[: max_frames if max_frames else None]
    out.parent.mkdir(parents=True, exist_ok=True)
    # Written as <out.parent>/.<name>.partial-<pid>/<name> (rosbags names the .mcap after its
    # directory), then moved to `out`: a failed run never leaves anything at `out`.
    staging = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    tmp = staging / out.name
    report = ConvertReport(bag=out)
    started = time.monotonic()
    sink = _BagSink(tmp, compress)
    try:
        hd_map = scenario.hd_map()
        tf = TfTree()
        loop_started = time.monotonic()
        frames = read_ahead(scenario_dir, fmt, indices, crop)
        for index, frame in _progress(frames, len(indices), f"convert {scenario.name}", progress):
            if isinstance(frame, DataFormatError):
                if not skip_bad:
                    raise frame
                report.skipped.append((index, str(frame)))
                continue
            stamp = epoch + scenario.stamp_ns(index)
            sink.write("/clock", Clock(clock=time_from_ns(stamp)), stamp)
            if hd_map is not None and report.frames == 0:
                sink.write("/gt/road", raster_to_occupancy_grid(hd_map, stamp), stamp)
            for topic, msg in _frame_messages(frame, stamp, tf):
                sink.write(topic, msg, stamp)
            for cav in frame.cavs:
                report.points[cav.cav_id] = report.points.get(cav.cav_id, 0) + len(cav.points)
            report.frames += 1
        report.frame_seconds = time.monotonic() - loop_started
        sink.close()
    except BaseException:
        sink.abort()
        shutil.rmtree(staging, ignore_errors=True)
        raise
    if report.frames == 0:
        shutil.rmtree(staging, ignore_errors=True)
        raise DataFormatError(f"{scenario_dir}: no readable frame to convert")
    tmp.rename(out)
    staging.rmdir()
    report.messages, report.bytes = sink.messages, sink.bytes
    report.base_link_offset = tf.offsets
    report.seconds = time.monotonic() - started
    return report


def _progress(items: Iterator[Any], total: int, desc: str, enabled: bool) -> Any:
    if not enabled:
        return items
    from tqdm import tqdm

    return tqdm(items, total=total, desc=desc, unit="frame")
