"""cav_node: one per CAV. LiDAR -> evidential BEV map (GevBEV) -> answers CPM requests.

Topics (private; the demo and the launch file remap them to /cav_<id>/..., docs/dataflow.md):
  in   ~/input/points sensor_msgs/PointCloud2 (sensor data QoS), ~/input/pose
       geometry_msgs/PoseStamped (the LiDAR pose in "map"), ~/input/cpm_request CpmRequest
  out  ~/output/evidential_map EvidentialMap, ~/output/proposals BoxArray,
       ~/output/cpm_response CpmResponse (proposals, and keypoints when the request asks for
       stage two), ~/output/keypoints PointCloud2 (x, y, z, features: for the ego's ego_node),
       ~/output/viewer/road_confidence, ~/output/viewer/road_uncertainty OccupancyGrid,
       ~/output/viewer/boxes MarkerArray, /diagnostics
Only the newest cloud is processed: one that arrives while the model runs replaces the
waiting one (counted as a drop). A bad message is logged and counted; the node goes on.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from gevbev_core.cooperative import FrameEvidence, Responder
from gevbev_core.cooperative.poses import PoseBook
from gevbev_core.data.types import GridSpec
from gevbev_core.memory import keep_freed_memory
from gevbev_core.trust import Gate
from gevbev_ros.bridge.answers import ResponseEncoder
from gevbev_ros.bridge.cpm import request_from_msg
from gevbev_ros.bridge.geometry import matrix_from_pose, ns_from_time
from gevbev_ros.bridge.msgtypes import cpm_qos, default_qos
from gevbev_ros.bridge.pointcloud import from_pointcloud2
from gevbev_ros.bridge.security import REQUEST_DEPTH, Draining, receive
from gevbev_ros.diagnostics import Health, Reporter, log_matches
from gevbev_ros.inputs import Decoder
from gevbev_ros.newest import NewestOnly
from gevbev_ros.node_params import CavNodeParams
from gevbev_ros.outputs import CavOutputs
from gevbev_ros.params import Counters, declare, watch_live
from gevbev_ros.spin import report_on_exit, run_node
from gevbev_ros.weights import load_perception

#: counters whose growth makes /diagnostics WARN
WARN_ON = (
    "dropped_stale", "pose_missing", "bad_cloud", "bad_pose", "bad_request", "empty_clouds",
    "failed_frames", "failed_responses", "keypoints_not_encodable",
)  # fmt: skip


class CavNode:
    """The ROS wiring around gevbev_core's Perception (model) and Responder (CPM answers)."""

    def __init__(self, node: Any, params: CavNodeParams) -> None:
        from geometry_msgs.msg import PoseStamped
        from gevbev_msgs.msg import CpmRequest
        from sensor_msgs.msg import PointCloud2

        if not params.cav_id:
            raise ValueError("cav_node: parameter cav_id is required (e.g. -p cav_id:=641)")
        self.node, self.params, self.log = node, params, node.get_logger()
        self.gate = Gate.open(params.security, params.keys_dir, params.cav_id)
        self.perception = load_perception(
            params.checkpoint, params.device, params.threads, params.head_precision,
            max_keypoints=params.max_keypoints,
        )  # fmt: skip
        self.grid = GridSpec.centered(params.grid_extent, params.grid_resolution)
        self.frame_id = f"cav_{params.cav_id}/lidar"
        self.request_class = CpmRequest
        # cpm_encoding and keypoint_encoding are live, as is u_coop
        self.encoder = ResponseEncoder(
            self.frame_id, self.gate, params.cpm_encoding, params.keypoint_encoding
        )
        self.responder = Responder(
            params.cav_id, u_coop=params.u_coop, keep_frames=params.keep_frames,
            size_of=self.encoder.size,
        )  # fmt: skip
        self.counters = Counters()
        self.decoded = Decoder(self.counters, self.log)
        health = Health(["points"], WARN_ON, stale_s=params.input_timeout)
        self.health = Reporter(node, health, f"gevbev/cav_node/{params.cav_id}", params.cav_id)
        self.poses = PoseBook(keep=4 * params.keep_frames)
        self.processing_ms: list[float] = []
        self.out = CavOutputs(
            node, cav_id=params.cav_id, grid=self.grid, frame_id=self.frame_id,
            with_cells=params.publish_cells, viewer=params.publish_viewer_layers,
            cpm=cpm_qos(params.cpm_reliability, params.cpm_lifespan_ms), encoder=self.encoder,
            counters=self.counters, log=self.log,
        )  # fmt: skip
        rel = default_qos("gevbev_msgs/msg/EvidentialMap", "")
        cloud_qos = default_qos("sensor_msgs/msg/PointCloud2", "")
        node.create_subscription(
            PointCloud2, "~/input/points", self.on_cloud, cloud_qos,
            event_callbacks=log_matches(self.log, "points"),
        )  # fmt: skip
        node.create_subscription(PoseStamped, "~/input/pose", self.on_pose, rel)
        # the reader keeps a deep queue (a flood must not push real requests out before the
        # drain refuses it), no lifespan; the lifespan and KEEP_LAST 4 are the writers'
        deep = cpm_qos(params.cpm_reliability, depth=REQUEST_DEPTH)
        Draining(node, CpmRequest, "~/input/cpm_request", self.on_request, deep)
        node.create_timer(params.summary_period, self.summary)
        watch_live(node, CavNodeParams, self.set_live)
        # the newest cloud waits for the model; one arriving meanwhile replaces it
        self.worker = NewestOnly(self.process, self.frame_failed, name="inference")

    def set_live(self, name: str, value: Any) -> None:
        """A live parameter changed: the next answer (u_coop, cpm_encoding) or frame
        (keypoint_encoding) uses it."""
        if name == "u_coop":
            self.responder.u_coop = value
        elif name == "cpm_encoding":
            self.encoder.encoding = value
        elif name == "keypoint_encoding":
            self.encoder.keypoint_encoding = value
        self.log.info(f"parameter {name} := {value}")

    # ------------------------------------------------------------------ callbacks (executor)
    def on_cloud(self, msg: Any) -> None:
        self.counters.add("clouds")
        self.health.heard("points")
        points = int(msg.width) * int(msg.height)
        if points > self.params.max_points:  # refused before it replaces a waiting cloud
            self.counters.add("cloud_too_large")
            self.log.error(
                f"cloud of {points:,} points refused (max_points {self.params.max_points:,})"
            )
            return
        if self.worker.offer((ns_from_time(msg.header.stamp), msg)):
            self.counters.add("dropped_stale")

    def on_pose(self, msg: Any) -> None:
        def keep(m: Any) -> bool:  # PoseBook.add refuses a pose that is not rigid
            self.poses.add(ns_from_time(m.header.stamp), matrix_from_pose(m.pose))
            return True

        if self.decoded(keep, msg, "bad_pose", "pose"):
            self.counters.add("poses")

    def on_request(self, raw: bytes, _info: Any) -> None:
        msg = receive(
            raw, self.request_class, self.gate, self.counters, skip=self.own_request, log=self.log
        )
        if msg is None:
            return
        what = f"CpmRequest from {msg.ego_id!r} seq {msg.seq}"
        request = self.decoded(request_from_msg, msg, "bad_request", what)
        if request is not None:
            self.counters.add("requests")
            self.out.publish_answers(self.responder.submit(request))

    def own_request(self, ego_id: str, key: tuple[object, ...]) -> bool:
        """Our own request (we are the ego's cav_node): nothing to check or decode."""
        return ego_id == self.params.cav_id

    # ------------------------------------------------------------------ inference thread
    def frame_failed(self, job: tuple[int, Any], exc: Exception) -> None:
        self.counters.add("failed_frames")
        self.log.error(f"frame {job[0]}: {type(exc).__name__}: {exc}")

    def process(self, job: tuple[int, Any]) -> None:
        (stamp_ns, msg), started = job, time.monotonic()
        cloud = self.decoded(
            lambda m: from_pointcloud2(m, self.params.intensity_scale), msg, "bad_cloud",
            f"cloud {stamp_ns}",
        )  # fmt: skip
        if cloud is None:
            return
        if cloud.frame_id != self.frame_id:
            self.counters.add("foreign_frame")
        (pred,), (stats,) = self.perception.infer_with_stats([cloud])
        if stats.non_finite:
            self.counters.add("non_finite_points", stats.non_finite)
        if stats.points_in == stats.non_finite:
            self.counters.add("empty_clouds")
        found = self.poses.at(stamp_ns)  # looked up now: the pose may follow its cloud
        if found is None:  # where would the map be? Skipped, not placed at the origin
            self.counters.add("pose_missing")
            self.log.warning(f"cloud {stamp_ns}: no pose within 50 ms, frame skipped")
            return
        pose, exact = found
        if not exact:
            self.counters.add("pose_not_exact")
        kp = pred.keypoints
        if kp is not None:
            try:
                self.encoder.prepare(kp)
            except ValueError as exc:  # the frame still answers, without stage two
                self.counters.add("keypoints_not_encodable")
                self.log.error(f"keypoints not shared: {exc}")
                kp = None
        rasters = self.out.rasters(pred)  # for the map and the answers' ranking alike
        frame = FrameEvidence.of_prediction(
            stamp_ns, pose, pred, kp, self.grid, own_rasters=rasters
        )
        elapsed = time.monotonic() - started
        self.processing_ms.append(1000 * elapsed)
        self.out.publish(stamp_ns, pose, pred, elapsed, rasters)
        self.out.publish_answers(self.responder.add_frame(frame))

    # ------------------------------------------------------------------ diagnostics
    def summary(self, publish: bool = True) -> None:
        times = self.processing_ms[-100:]
        median = float(np.median(times)) if times else float("nan")
        values = dict(self.counters.values)
        prefix = (
            f"cav {self.params.cav_id}: {values.get('clouds', 0)} clouds, "
            f"{values.get('dropped_stale', 0)} dropped, {values.get('responses', 0)} responses, "
            f"median {median:.0f} ms/frame; "
        )
        self.health.report(
            values, f"median {median:.0f} ms/frame", prefix, publish=publish,
            median_ms=f"{median:.1f}",
        )  # fmt: skip

    def final(self) -> dict[str, Any]:
        return {
            "cav_id": self.params.cav_id,
            "counters": dict(self.counters.values),
            "processing_ms": self.processing_ms,
            "published_responses": self.out.answer_times.published,
            "answer_ms": self.out.answer_times.total_ms,
            "answer_stages_ms": self.out.answer_times.stages_ms,
            "security": self.gate.summary(),
        }

    def close(self) -> None:
        self.worker.close()


def main(argv: Sequence[str] | None = None) -> int:
    def build(node: Any) -> CavNode:
        return CavNode(node, declare(node, CavNodeParams))

    keep_freed_memory()  # the model's buffers are reused frame after frame, not faulted in
    return run_node("cav_node", build, argv, on_exit=report_on_exit("cav_node"))


if __name__ == "__main__":
    sys.exit(main())
