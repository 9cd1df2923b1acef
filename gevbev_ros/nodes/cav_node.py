"""cav_node: one per CAV. LiDAR -> evidential BEV map (GevBEV) -> answers CPM requests.

Topics (CAV id 641 as example; all under /cav_641):
  in   /cav_641/lidar/points  sensor_msgs/PointCloud2 (sensor data QoS), /cav_641/pose
       geometry_msgs/PoseStamped (the LiDAR pose in "map"), /cpm/request gevbev_msgs/CpmRequest
  out  /cav_641/evidential_map gevbev_msgs/EvidentialMap, /cav_641/proposals gevbev_msgs/BoxArray,
       /cav_641/cpm/response gevbev_msgs/CpmResponse (with proposals and stage-two keypoints
       when the request asks for them), /cav_641/keypoints sensor_msgs/PointCloud2 (x, y, z
       and the learned keypoint features; for the ego's own ego_node),
       /cav_641/viewer/road_confidence and /cav_641/viewer/road_uncertainty
       nav_msgs/OccupancyGrid, /cav_641/viewer/boxes
       visualization_msgs/MarkerArray, /diagnostics
Only the newest cloud is processed: a cloud that arrives while the model runs replaces the
waiting one (counted as a drop). Messages are serialized once and published as those bytes,
so their size is exact. A bad message is logged and counted; the node goes on.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import threading
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gevbev_ros.params import Counters, param
from gevbev_ros.rosenv import apply_ros_environment


@dataclass(frozen=True)
class CavNodeParams:
    cav_id: str = param("", "CAV id: topics live under /cav_<id>/ (required)")
    checkpoint: str = param("", "model checkpoint (.pt); empty: the shipped default weights")
    device: str = param("cpu", "torch device: cpu or cuda")
    threads: int = param(2, "torch CPU threads", lo=1, hi=64)
    head_precision: str = param(
        "fp32", "distribution heads' dense convs: fp32 | bf16 (faster on CPUs with bf16)"
    )
    grid_extent: float = param(50.0, "half size (m) of the map's raster grid", lo=5.0, hi=200.0)
    grid_resolution: float = param(0.4, "cell size (m) of the map's raster grid", lo=0.1, hi=2.0)
    u_coop: float = param(1.0, "answer requested cells where u < u_coop", lo=0.01, hi=1.0)
    cpm_encoding: str = param("compact", "CPM cell evidence encoding: compact | float32")
    keypoint_encoding: str = param("compact", "stage-two keypoints on the wire: compact | float32")
    keep_frames: int = param(10, "recent predictions kept to answer requests", lo=1, hi=200)
    max_keypoints: int = param(
        0, "stage-two keypoints shared per frame at most; 0: the model's own cap", lo=0, hi=65536
    )
    publish_cells: bool = param(True, "add the observed-cell raster to the map message")
    publish_viewer_layers: bool = param(True, "publish OccupancyGrid / MarkerArray layers")
    summary_period: float = param(5.0, "seconds between summary log lines", lo=0.5, hi=3600.0)


@dataclass
class FrameResult:
    stamp_ns: int
    t_map_from_sensor: np.ndarray
    prediction: Any
    packed_keypoints: bytes | None = None  # COMPACT keypoints, encoded once per frame


class CavNode:
    """The ROS wiring around gevbev_core's Perception (model) and CPM response selection."""

    def __init__(self, node: Any, params: CavNodeParams) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped
        from gevbev_msgs.msg import BoxArray, CpmRequest, CpmResponse, EvidentialMap
        from nav_msgs.msg import OccupancyGrid
        from sensor_msgs.msg import PointCloud2
        from visualization_msgs.msg import MarkerArray

        from gevbev_core.data.types import GridSpec
        from gevbev_ros.bridge.msgtypes import default_qos
        from gevbev_ros.weights import load_perception

        if not params.cav_id:
            raise ValueError("cav_node: parameter cav_id is required (e.g. -p cav_id:=641)")
        for name in ("cpm_encoding", "keypoint_encoding"):
            if getattr(params, name) not in ("compact", "float32"):
                raise ValueError(
                    f"cav_node: {name} must be compact or float32, got {getattr(params, name)!r}"
                )
        self.node, self.params = node, params
        self.log = node.get_logger()
        self.perception = load_perception(
            params.checkpoint, params.device, params.threads, params.head_precision
        )
        head = self.perception.model.roi_head
        if head is not None and params.max_keypoints > 0:
            head.config = dataclasses.replace(head.config, max_keypoints=params.max_keypoints)
        self.grid = GridSpec.centered(params.grid_extent, params.grid_resolution)
        self.counters = Counters()
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.pending: tuple[int, Any] | None = None
        self.poses: OrderedDict[int, np.ndarray] = OrderedDict()
        self.results: OrderedDict[int, FrameResult] = OrderedDict()
        self.requests: list[Any] = []
        self.processing_ms: list[float] = []
        self.published: list[tuple[str, int, int]] = []  # (ego id, request seq, bytes)
        self.answer_ms: list[float] = []  # request received -> response published
        # per answer, ms: request waiting in the queue, field evaluation, message, publish
        self.answer_stages: dict[str, list[float]] = {}
        self.stopping = False
        ns = f"/cav_{params.cav_id}"
        self.frame_id = f"cav_{params.cav_id}/lidar"
        reliable = default_qos("gevbev_msgs/msg/EvidentialMap", "")
        self.pub_map = node.create_publisher(EvidentialMap, f"{ns}/evidential_map", reliable)
        self.pub_props = node.create_publisher(BoxArray, f"{ns}/proposals", reliable)
        self.pub_resp = node.create_publisher(CpmResponse, f"{ns}/cpm/response", reliable)
        self.pub_kpts = node.create_publisher(PointCloud2, f"{ns}/keypoints", reliable)
        self.pub_conf = node.create_publisher(OccupancyGrid, f"{ns}/viewer/road_confidence", 1)
        self.pub_unc = node.create_publisher(OccupancyGrid, f"{ns}/viewer/road_uncertainty", 1)
        self.pub_boxes = node.create_publisher(MarkerArray, f"{ns}/viewer/boxes", 1)
        self.pub_diag = node.create_publisher(DiagnosticArray, "/diagnostics", 10)
        cloud_qos = default_qos("sensor_msgs/msg/PointCloud2", "")
        node.create_subscription(PointCloud2, f"{ns}/lidar/points", self.on_cloud, cloud_qos)
        node.create_subscription(PoseStamped, f"{ns}/pose", self.on_pose, reliable)
        node.create_subscription(CpmRequest, "/cpm/request", self.on_request, reliable)
        node.create_timer(params.summary_period, self.summary)
        self.worker = threading.Thread(target=self.run, name="inference", daemon=True)
        self.worker.start()

    # ------------------------------------------------------------------ callbacks (executor)
    def on_cloud(self, msg: Any) -> None:
        from gevbev_ros.bridge.geometry import ns_from_time

        self.counters.add("clouds")
        with self.lock:
            if self.pending is not None:
                self.counters.add("dropped_stale")
            self.pending = (ns_from_time(msg.header.stamp), msg)
        self.wake.set()

    def on_pose(self, msg: Any) -> None:
        from gevbev_ros.bridge.geometry import matrix_from_pose, ns_from_time

        try:
            t = matrix_from_pose(msg.pose)
        except ValueError as exc:
            self.counters.add("bad_pose")
            self.log.error(f"pose: {exc}")
            return
        with self.lock:
            self.poses[ns_from_time(msg.header.stamp)] = t
            while len(self.poses) > 4 * self.params.keep_frames:
                self.poses.popitem(last=False)

    def on_request(self, msg: Any) -> None:
        from gevbev_core.errors import CpmDecodeError
        from gevbev_ros.bridge.cpm import request_from_msg

        if msg.ego_id == self.params.cav_id:
            return  # our own request (we are the ego's cav_node)
        if msg.recipients and self.params.cav_id not in msg.recipients:
            self.counters.add("requests_not_for_me")
            return
        try:
            request = request_from_msg(msg)
        except (CpmDecodeError, ValueError) as exc:
            self.counters.add("bad_request")
            self.log.error(f"CpmRequest from {msg.ego_id!r} seq {msg.seq}: {exc}")
            return
        self.counters.add("requests")
        with self.lock:
            self.requests.append(
                (request, msg.header.frame_id, time.monotonic(), bool(msg.stage_two))
            )
        self.answer_ready()

    # ------------------------------------------------------------------ inference thread
    def run(self) -> None:
        while not self.stopping:
            if not self.wake.wait(0.2):
                continue
            self.wake.clear()
            with self.lock:
                job, self.pending = self.pending, None
            if job is None:
                continue
            try:
                self.process(*job)
            except Exception as exc:
                self.counters.add("failed_frames")
                self.log.error(f"frame {job[0]}: {type(exc).__name__}: {exc}")

    def process(self, stamp_ns: int, msg: Any) -> None:
        from gevbev_ros.bridge.pointcloud import CloudFormatError, from_pointcloud2

        started = time.monotonic()
        try:
            cloud = from_pointcloud2(msg)
        except CloudFormatError as exc:
            self.counters.add("bad_cloud")
            self.log.error(f"cloud {stamp_ns}: {exc}")
            return
        if cloud.frame_id != self.frame_id:
            self.counters.add("foreign_frame")
        (prediction,), (stats,) = self.perception.infer_with_stats([cloud])
        if stats.non_finite:
            self.counters.add("non_finite_points", stats.non_finite)
        if stats.points_in == stats.non_finite:
            self.counters.add("empty_clouds")
        pose = self.pose_at(stamp_ns)
        packed = self.prepare_answers(prediction)
        with self.lock:
            self.results[stamp_ns] = FrameResult(stamp_ns, pose, prediction, packed)
            while len(self.results) > self.params.keep_frames:
                self.results.popitem(last=False)
        elapsed = time.monotonic() - started
        self.processing_ms.append(1000 * elapsed)
        self.publish_outputs(stamp_ns, pose, prediction, elapsed)
        self.answer_ready()

    def pose_at(self, stamp_ns: int) -> np.ndarray:
        with self.lock:
            if stamp_ns in self.poses:
                return self.poses[stamp_ns]
            if self.poses:
                nearest = min(self.poses, key=lambda s: abs(s - stamp_ns))
                self.counters.add("pose_not_exact")
                return self.poses[nearest]
        self.counters.add("pose_missing")
        return np.eye(4)

    def publish_outputs(self, stamp_ns: int, pose: np.ndarray, pred: Any, elapsed: float) -> None:
        from gevbev_core.data.types import Boxes3D
        from gevbev_core.evidential.field import EvidenceField, rasterize_shared
        from gevbev_ros.bridge.boxes import box_markers, to_box_array
        from gevbev_ros.bridge.evidential import map_to_msg
        from gevbev_ros.bridge.keypoints import keypoints_to_pointcloud2
        from gevbev_ros.bridge.wire import wire_bytes

        if pred.keypoints is not None and self.pub_kpts.get_subscription_count():
            # before the map: the ego's ego_node refines with them once the map has arrived
            self.pub_kpts.publish(wire_bytes(keypoints_to_pointcloud2(pred.keypoints, stamp_ns)))
        viewer = self.params.publish_viewer_layers and (
            self.pub_conf.get_subscription_count() or self.pub_unc.get_subscription_count()
        )
        gaussian = isinstance(pred.road, EvidenceField) and isinstance(pred.object, EvidenceField)
        # Both layers' observed cells, once, for the map message and the viewer grids.
        rasters = (
            rasterize_shared([pred.road, pred.object], self.grid)
            if gaussian and (self.params.publish_cells or viewer)
            else None
        )
        if gaussian:
            msg = map_to_msg(
                self.params.cav_id,
                stamp_ns,
                t_map_from_sensor=pose,
                grid=self.grid,
                road=pred.road,
                obj=pred.object,
                processing_time=elapsed,
                with_cells=self.params.publish_cells,
                rasters=rasters,
            )
            self.pub_map.publish(wire_bytes(msg))
        det = pred.detections
        boxes = Boxes3D(det.boxes, self.frame_id)
        self.pub_props.publish(wire_bytes(to_box_array(boxes, stamp_ns, det.scores)))
        if self.params.publish_viewer_layers:
            if viewer:
                self.publish_viewer(stamp_ns, pred, rasters[0] if rasters else None)
            if self.pub_boxes.get_subscription_count():
                self.pub_boxes.publish(
                    box_markers(boxes, stamp_ns, "detections", (1, 0.2, 0.2, 0.6))
                )

    def publish_viewer(
        self, stamp_ns: int, pred: Any, road_raster: tuple[np.ndarray, np.ndarray] | None
    ) -> None:
        """Road confidence and uncertainty grids (percent, -1 where unobserved); road_raster:
        the road field's rasterize on self.grid when already drawn."""
        from gevbev_core.evidential.dirichlet import probs_uncertainty
        from gevbev_core.evidential.field import EvidenceField
        from gevbev_ros.bridge.grid import to_occupancy_grid

        if isinstance(pred.road, EvidenceField):  # observed cells only
            cells, ev = road_raster if road_raster is not None else pred.road.rasterize(self.grid)
            p, u = probs_uncertainty(ev)
        else:  # the bev ablation's softmax field gives probabilities and uncertainty
            cells, p, u = pred.road.rasterize(self.grid)
        conf = np.full(self.grid.num_cells, -1, np.int8)
        unc = np.full(self.grid.num_cells, -1, np.int8)
        conf[cells] = np.round(100 * p[:, 0])
        unc[cells] = np.round(100 * u)
        shape = (self.grid.height, self.grid.width)
        self.pub_conf.publish(
            to_occupancy_grid(conf.reshape(shape), self.grid, self.frame_id, stamp_ns)
        )
        self.pub_unc.publish(
            to_occupancy_grid(unc.reshape(shape), self.grid, self.frame_id, stamp_ns)
        )

    # ------------------------------------------------------------------ CPM responses
    def prepare_answers(self, pred: Any) -> bytes | None:
        """Build the fields' search structures and encode the keypoints now (neither depends
        on the request), so a request only evaluates the fields; the COMPACT keypoints."""
        from gevbev_core.cpm.keypoint_encoding import encode_keypoints
        from gevbev_core.evidential.field import EvidenceField

        for layer in (pred.road, pred.object):
            if isinstance(layer, EvidenceField):
                layer.prepare()
        if pred.keypoints is None or self.params.keypoint_encoding != "compact":
            return None
        try:
            return encode_keypoints(pred.keypoints)
        except ValueError as exc:  # the frame still answers, without stage two
            self.counters.add("keypoints_not_encodable")
            self.log.error(f"keypoints not shared: {exc}")
            return None

    def shared(self, result: FrameResult) -> Any:
        """The frame's keypoints to share, or None (no stage two, or not encodable)."""
        kp = result.prediction.keypoints
        if self.params.keypoint_encoding == "compact" and result.packed_keypoints is None:
            return None
        return kp

    def answer_ready(self) -> None:
        """Answer every queued request whose frame we have (or have passed)."""
        with self.lock:
            queue, self.requests = self.requests, []
            results = dict(self.results)
        keep = []
        for request, frame_id, received, stage_two in queue:
            result = results.get(request.stamp_ns)
            newest = max(results) if results else None
            if result is None and (newest is None or newest < request.stamp_ns):
                keep.append((request, frame_id, received, stage_two))  # frame still coming
                continue
            if result is None:
                older = [s for s in results if s <= request.stamp_ns]
                if not older:
                    self.counters.add("requests_too_old")
                    continue
                result = results[max(older)]
                self.counters.add("answered_with_older_frame")
            self._stage("queued", received)
            try:
                self.respond(request, frame_id, result, stage_two=stage_two)
                self.answer_ms.append(1000 * (time.monotonic() - received))
            except Exception as exc:
                self.counters.add("failed_responses")
                self.log.error(f"response to {request.ego_id}/{request.seq}: {exc}")
        if keep:
            with self.lock:
                self.requests = keep + self.requests

    def respond(
        self, request: Any, frame_id: str, result: FrameResult, *, stage_two: bool = False
    ) -> None:
        """Publish the response; stage_two: with this frame's keypoints (if the model has
        stage two)."""
        from gevbev_core.cpm.select import make_response
        from gevbev_core.evidential.field import EvidenceField
        from gevbev_ros.bridge.cpm import response_to_msg
        from gevbev_ros.bridge.wire import wire_bytes

        pred = result.prediction
        if not isinstance(pred.road, EvidenceField):
            self.counters.add("no_evidence_variant")
            return
        t = time.monotonic()
        response = make_response(
            request,
            pred.road,
            pred.object,
            result.t_map_from_sensor,
            self.params.u_coop,
            sender_id=self.params.cav_id,
            stamp_ns=result.stamp_ns,
        )
        t = self._stage("make_response", t)
        det = pred.detections
        msg = response_to_msg(
            response,
            request,
            self.frame_id,
            encoding=self.params.cpm_encoding,  # type: ignore[arg-type]
            proposals=(det.boxes, det.scores),
            keypoints=(kp.xyz, kp.features) if stage_two and (kp := self.shared(result)) else None,
            keypoint_encoding=self.params.keypoint_encoding,  # type: ignore[arg-type]
            packed_keypoints=result.packed_keypoints,
        )
        data = wire_bytes(msg)
        t = self._stage("message", t)
        self.pub_resp.publish(data)
        self._stage("publish", t)
        self.published.append((request.ego_id, request.seq, len(data)))
        self.counters.add("responses")

    def _stage(self, name: str, since: float) -> float:
        now = time.monotonic()
        self.answer_stages.setdefault(name, []).append(1000 * (now - since))
        return now

    # ------------------------------------------------------------------ diagnostics
    def summary(self, publish: bool = True) -> None:
        times = self.processing_ms[-100:]
        median = float(np.median(times)) if times else float("nan")
        values = dict(self.counters.values)
        self.log.info(
            f"cav {self.params.cav_id}: {values.get('clouds', 0)} clouds, "
            f"{values.get('dropped_stale', 0)} dropped, {values.get('responses', 0)} responses, "
            f"median {median:.0f} ms/frame, counters {values}"
        )
        if publish:
            self.pub_diag.publish(
                self.counters.diagnostics(
                    f"gevbev/cav_node/{self.params.cav_id}",
                    self.params.cav_id,
                    f"median {median:.0f} ms/frame",
                    median_ms=f"{median:.1f}",
                )
            )

    def close(self) -> None:
        self.stopping = True
        self.wake.set()
        self.worker.join(5)


def main(argv: Sequence[str] | None = None) -> int:
    apply_ros_environment()
    import rclpy

    from gevbev_ros.params import declare
    from gevbev_ros.spin import until_shutdown

    rclpy.init(args=list(argv) if argv is not None else sys.argv)
    node = rclpy.create_node("cav_node")
    try:
        params = declare(node, CavNodeParams)
        cav = CavNode(node, params)
    except Exception as exc:
        node.get_logger().fatal(f"cannot start: {exc}")
        node.destroy_node()
        rclpy.try_shutdown()
        return 2
    node.get_logger().info(f"cav_node {params.cav_id} ready")
    print(f"cav_node {params.cav_id}: ready", flush=True)
    try:
        with until_shutdown(node):
            rclpy.spin(node)
    finally:
        cav.close()
        cav.summary(publish=False)  # the context may already be shut down (Ctrl-C)
        final = {
            "cav_id": params.cav_id,
            "counters": dict(cav.counters.values),
            "processing_ms": cav.processing_ms,
            "published_responses": cav.published,
            "answer_ms": cav.answer_ms,
            "answer_stages_ms": cav.answer_stages,
        }
        print(f"cav_node final: {json.dumps(final)}", flush=True)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
