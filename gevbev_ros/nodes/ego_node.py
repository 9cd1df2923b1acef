"""ego_node: requests CPMs where the ego is uncertain, fuses the answers, publishes the result.

Per ego map (/cav_<ego>/evidential_map from the ego's own cav_node) and per request mode
(cpm_all: cared area = the whole grid, u >= u_ego; cpm_road: only HD-map road cells (from the
latched /gt/road map); share_all: every cell, the baseline), it publishes a CpmRequest on
/cpm/request, collects the /cav_*/cpm/response answers until the deadline (default 50 ms after
the request), fuses the evidence by summation and publishes /ego/fused_map (EvidentialMap,
raster part) for the primary mode, /ego/fused_boxes (late fusion of the ego's stage-one
boxes and the proposals inside the fused responses, refined by stage two)
and /ego/stats (gevbev_msgs/FusionStats per mode: bytes per sender and layer, late / missing,
latency, and IoU against the ground-truth topics when they are published). The ego's own car
(a box of ego_length x ego_width m centred ego_offset_x m ahead of its LiDAR) is dropped from
every sender's boxes before late fusion and from the refined boxes, and its footprint cells
are left out of the online object IoU (gevbev_core.boxes.ego). Late, duplicate or
malformed responses are counted and dropped; the node goes on.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gevbev_ros.params import Counters, param
from gevbev_ros.rosenv import apply_ros_environment

MODES = ("cpm_all", "cpm_road", "share_all")


@dataclass(frozen=True)
class EgoNodeParams:
    ego_id: str = param("", "the ego CAV id (its cav_node publishes /cav_<id>/evidential_map)")
    cavs: list[str] = param([""], "cooperative CAV ids expected to answer (for 'missing')")  # noqa: RUF009
    modes: list[str] = param(list(MODES), "request modes; the first is the fused output")  # noqa: RUF009
    u_ego: float = param(0.5, "request cells where the ego's u >= u_ego", lo=0.0, hi=1.0)
    deadline_ms: float = param(
        50.0, "responses later than this after the request are dropped", lo=1.0, hi=10000.0
    )
    grid_extent: float = param(50.0, "half size (m) of the request grid", lo=5.0, hi=200.0)
    grid_resolution: float = param(0.4, "cell size (m) of the request grid", lo=0.1, hi=2.0)
    summary_period: float = param(5.0, "seconds between summary log lines", lo=0.5, hi=3600.0)
    checkpoint: str = param(
        "", "checkpoint whose stage-two RoI head refines the fused boxes; empty: shipped weights"
    )
    stage_two: bool = param(
        True, "ask the primary mode's responses for keypoints and refine the fused boxes"
    )
    ego_length: float = param(
        4.41, "length (m) of the ego's own car: dropped from the fused boxes", lo=0.5, hi=30.0
    )
    ego_width: float = param(
        1.98, "width (m) of the ego's own car: dropped from the fused boxes", lo=0.3, hi=5.0
    )
    ego_offset_x: float = param(
        0.0, "how far (m) the centre of the ego's car lies ahead of its LiDAR", lo=-15.0, hi=15.0
    )


@dataclass
class Pending:
    """One request waiting for its answers."""

    mode: str
    request: Any  # CpmRequestData
    published: float  # monotonic
    deadline: float  # monotonic
    ego_road: Any
    ego_object: Any
    stamp_ns: int
    responses: list[tuple[Any, int, int]] = field(default_factory=list)  # (msg, bytes, ns)
    # response_from_msg of each response, decoded on arrival (a CpmDecodeError if it failed)
    decoded: list[Any] = field(default_factory=list)
    keypoints_used: int = 0  # stage two: keypoints read / fused boxes refined
    boxes_refined: int = 0


class EgoNode:
    def __init__(self, node: Any, params: EgoNodeParams) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from gevbev_msgs.msg import (
            BoxArray,
            CpmRequest,
            CpmResponse,
            EvidentialMap,
            FusionStats,
        )
        from nav_msgs.msg import OccupancyGrid
        from sensor_msgs.msg import PointCloud2

        from gevbev_core.boxes.ego import ego_cells
        from gevbev_core.data.types import GridSpec
        from gevbev_ros.bridge.msgtypes import default_qos
        from gevbev_ros.weights import load_roi_head

        if not params.ego_id:
            raise ValueError("ego_node: parameter ego_id is required (e.g. -p ego_id:=641)")
        bad = [m for m in params.modes if m not in MODES]
        if bad or not params.modes:
            raise ValueError(f"ego_node: modes must be among {MODES}, got {params.modes}")
        self.node, self.params = node, params
        self.log = node.get_logger()
        self.grid = GridSpec.centered(params.grid_extent, params.grid_resolution)
        self.cell_centers = self.grid.cell_centers()
        # the ego's own car in its sensor frame (BEV: z and height do not enter the rule)
        self.ego_box = np.array(
            [params.ego_offset_x, 0.0, 0.0, params.ego_length, params.ego_width, 1.6, 0.0]
        )
        self.ego_cells = ego_cells(self.cell_centers, self.ego_box)
        self.gt_cache: dict[int, dict[str, np.ndarray]] = {}  # stamp -> GT masks on the grid
        self.road_cache: tuple[int, Any, np.ndarray] | None = None  # (stamp, map, road cells)
        self.expected = [c for c in params.cavs if c and c != params.ego_id]
        self.counters = Counters()
        self.lock = threading.Lock()
        self.seq = 0
        self.pending: dict[int, Pending] = {}
        self.sent_at: dict[int, float] = {}
        self.hd_map: Any = None
        self.gt_boxes: dict[int, Any] = {}
        self.ego_proposals: tuple[int, Any, np.ndarray] | None = None  # (stamp, boxes, scores)
        self.latencies: list[float] = []
        self.roi_head = load_roi_head(params.checkpoint) if params.stage_two else None
        if params.stage_two and self.roi_head is None:
            self.log.warning(
                "stage_two: the checkpoint has no RoI head; fused boxes stay stage one"
            )
        self.ego_keypoints: OrderedDict[int, Any] = OrderedDict()  # stamp -> Keypoints
        self.classes = {"response": CpmResponse}
        reliable = default_qos("gevbev_msgs/msg/CpmRequest", "")
        self.pub_request = node.create_publisher(CpmRequest, "/cpm/request", reliable)
        self.pub_fused = node.create_publisher(EvidentialMap, "/ego/fused_map", reliable)
        self.pub_boxes = node.create_publisher(BoxArray, "/ego/fused_boxes", reliable)
        self.pub_stats = node.create_publisher(FusionStats, "/ego/stats", reliable)
        self.pub_diag = node.create_publisher(DiagnosticArray, "/diagnostics", 10)
        ego_ns = f"/cav_{params.ego_id}"
        node.create_subscription(EvidentialMap, f"{ego_ns}/evidential_map", self.on_map, reliable)
        latched = default_qos("nav_msgs/msg/OccupancyGrid", "/gt/road")
        node.create_subscription(OccupancyGrid, "/gt/road", self.on_road, latched)
        node.create_subscription(BoxArray, "/gt/objects", self.on_gt_objects, reliable)
        # the ego's own boxes; the cooperative CAVs' come inside their responses
        node.create_subscription(BoxArray, f"{ego_ns}/proposals", self.on_ego_proposals, reliable)
        if self.roi_head is not None:
            node.create_subscription(
                PointCloud2, f"{ego_ns}/keypoints", self.on_ego_keypoints, reliable
            )
        self.response_subs: dict[str, Any] = {}
        for cav in [*self.expected, params.ego_id]:
            self.subscribe_cav(cav)
        node.create_timer(0.005, self.check_deadlines)
        node.create_timer(params.summary_period, self.summary)
        node.create_timer(1.0, self.discover)

    # ------------------------------------------------------------------ subscriptions
    def subscribe_cav(self, cav: str) -> None:
        from gevbev_msgs.msg import CpmResponse

        from gevbev_ros.bridge.msgtypes import default_qos

        if cav in self.response_subs:
            return
        qos = default_qos("gevbev_msgs/msg/CpmResponse", "")
        topic = f"/cav_{cav}/cpm/response"
        self.response_subs[cav] = self.node.create_subscription(
            CpmResponse, topic, self.on_response, qos, raw=True
        )

    def discover(self) -> None:
        """Also listen to CAVs that were not listed in `cavs` (their responses still count)."""
        for topic, _ in self.node.get_topic_names_and_types():
            if topic.startswith("/cav_") and topic.endswith("/cpm/response"):
                self.subscribe_cav(topic[len("/cav_") : -len("/cpm/response")])

    def on_road(self, msg: Any) -> None:
        from gevbev_ros.bridge.grid import occupancy_grid_to_raster

        try:
            self.hd_map = occupancy_grid_to_raster(msg)
        except ValueError as exc:
            self.counters.add("bad_hd_map")
            self.log.error(f"/gt/road: {exc}")

    def on_gt_objects(self, msg: Any) -> None:
        from gevbev_ros.bridge.boxes import from_box_array
        from gevbev_ros.bridge.geometry import ns_from_time

        try:
            boxes, _ = from_box_array(msg)
        except ValueError as exc:
            self.counters.add("bad_gt_objects")
            self.log.error(f"/gt/objects: {exc}")
            return
        with self.lock:
            self.gt_boxes[ns_from_time(msg.header.stamp)] = boxes
            while len(self.gt_boxes) > 50:
                self.gt_boxes.pop(min(self.gt_boxes))

    def on_ego_keypoints(self, msg: Any) -> None:
        from gevbev_ros.bridge.geometry import ns_from_time
        from gevbev_ros.bridge.keypoints import keypoints_from_pointcloud2
        from gevbev_ros.bridge.pointcloud import CloudFormatError

        try:
            kp = keypoints_from_pointcloud2(msg)
        except (CloudFormatError, ValueError) as exc:
            self.counters.add("bad_keypoints")
            self.log.error(f"/cav_{self.params.ego_id}/keypoints: {exc}")
            return
        with self.lock:
            self.ego_keypoints[ns_from_time(msg.header.stamp)] = kp
            while len(self.ego_keypoints) > 10:
                self.ego_keypoints.popitem(last=False)

    def on_ego_proposals(self, msg: Any) -> None:
        from gevbev_ros.bridge.boxes import from_box_array
        from gevbev_ros.bridge.geometry import ns_from_time

        try:
            boxes, scores = from_box_array(msg)
        except ValueError as exc:
            self.counters.add("bad_proposals")
            self.log.error(f"/cav_{self.params.ego_id}/proposals: {exc}")
            return
        self.ego_proposals = (ns_from_time(msg.header.stamp), boxes, scores)

    # ------------------------------------------------------------------ requests
    def on_map(self, msg: Any) -> None:
        try:
            self.request_for(msg)
        except Exception as exc:
            self.counters.add("failed_maps")
            self.log.error(f"ego map {msg.header.stamp.sec}.{msg.header.stamp.nanosec}: {exc}")

    def request_for(self, msg: Any) -> None:
        from gevbev_core.cpm.fusion import GridEvidence
        from gevbev_core.cpm.select import (
            CpmRequestData,
            Strategy,
            make_request,
        )
        from gevbev_ros.bridge.cpm import request_to_msg
        from gevbev_ros.bridge.evidential import map_from_msg
        from gevbev_ros.bridge.geometry import ns_from_time
        from gevbev_ros.bridge.wire import wire_bytes

        data = map_from_msg(msg)
        stamp = ns_from_time(msg.header.stamp)
        self.counters.add("maps")
        # both layers in one neighbour search (they share their centres)
        road, obj = GridEvidence.from_sources([data.road, data.object], self.grid)
        # the ego's uncertainty is the same for every mode: computed once per map
        u_road, u_obj = road.uncertainty(), obj.uncertainty()
        for mode in self.params.modes:
            if mode == "share_all":
                cared, u_thr, strategy = None, 0.0, Strategy.ALL
            elif mode == "cpm_road":
                if self.hd_map is None:
                    self.counters.add("no_hd_map_for_cpm_road")
                    continue
                cared = self.road_cells(stamp, data.t_map_from_sensor)
                u_thr, strategy = self.params.u_ego, Strategy.ROAD
            else:
                cared, u_thr, strategy = None, self.params.u_ego, Strategy.ALL
            now = time.monotonic()
            deadline_ns = self.node.get_clock().now().nanoseconds + int(
                self.params.deadline_ms * 1e6
            )
            with self.lock:
                self.seq += 1
                seq = self.seq
            request = CpmRequestData(
                ego_id=self.params.ego_id,
                seq=seq,
                stamp_ns=stamp,
                t_map_from_ego=data.t_map_from_sensor,
                grid=self.grid,
                u_threshold=u_thr,
                strategy=strategy,
                road_mask=make_request(u_road, cared, u_thr),
                object_mask=make_request(u_obj, cared, u_thr),
                deadline_ns=deadline_ns,
            )
            pending = Pending(
                mode, request, now, now + self.params.deadline_ms / 1000, road, obj, stamp
            )
            with self.lock:
                self.pending[seq] = pending
                self.sent_at[seq] = now
            out = request_to_msg(request, data.frame_id)
            out.stage_two = self.roi_head is not None and mode == self.params.modes[0]
            self.pub_request.publish(wire_bytes(out))
            self.counters.add(f"requests_{mode}")

    def road_cells(self, stamp_ns: int, t_map_from_ego: np.ndarray) -> np.ndarray:
        """HD-map road cells of the grid at this frame: once per frame for cpm_road and GT."""
        cached = self.road_cache
        if cached is not None and cached[0] == stamp_ns and cached[1] is self.hd_map:
            return cached[2]
        from gevbev_core.cpm.select import road_cells_in_frame

        road = road_cells_in_frame(self.hd_map, self.grid, t_map_from_ego)
        self.road_cache = (stamp_ns, self.hd_map, road)
        return road

    # ------------------------------------------------------------------ responses
    def on_response(self, raw: bytes) -> None:
        from rclpy.serialization import deserialize_message

        from gevbev_core.errors import CpmDecodeError
        from gevbev_ros.bridge.cpm import response_from_msg

        now = time.monotonic()
        try:
            msg = deserialize_message(raw, self.classes["response"])
        except Exception as exc:
            self.counters.add("undecodable_responses")
            self.log.error(f"undecodable CpmResponse ({len(raw)} bytes): {exc}")
            return
        if msg.ego_id != self.params.ego_id:
            return
        with self.lock:
            pending = self.pending.get(int(msg.request_seq))
            if pending is None:
                self.counters.add("responses_unmatched")
                sent = self.sent_at.get(int(msg.request_seq))
                age = f"{1000 * (now - sent):.0f} ms after its request" if sent else "unknown seq"
                self.log.warning(
                    f"response from {msg.sender_id!r} to seq {msg.request_seq} arrived {age}, "
                    "after the request was closed"
                )
                return
            request = pending.request
        # arrival on the node clock, the clock of the request's deadline_ns (fuse checks it)
        arrival = self.node.get_clock().now().nanoseconds
        # decoded now, while the other responses are still on their way
        try:
            decoded: Any = response_from_msg(msg, request)
        except (CpmDecodeError, ValueError) as exc:  # never out of the callback
            decoded = exc if isinstance(exc, CpmDecodeError) else CpmDecodeError(str(exc))
        with self.lock:
            if self.pending.get(int(msg.request_seq)) is not pending:
                self.counters.add("responses_unmatched")  # closed by its deadline meanwhile
                return
            pending.responses.append((msg, len(raw), arrival))
            pending.decoded.append(decoded)
            done = self._complete(pending)
            if done:
                del self.pending[int(msg.request_seq)]
        if done:  # every expected CAV answered: fuse now, not at the next timer tick
            try:
                self.finish(pending, time.monotonic())
            except Exception as exc:
                self.counters.add("failed_fusions")
                self.log.error(f"fusion of request {pending.request.seq}: {exc}")

    def check_deadlines(self) -> None:
        now = time.monotonic()
        with self.lock:
            due = [s for s, p in self.pending.items() if now >= p.deadline or self._complete(p)]
            jobs = [self.pending.pop(s) for s in due]
        for job in jobs:
            try:
                self.finish(job, now)
            except Exception as exc:
                self.counters.add("failed_fusions")
                self.log.error(f"fusion of request {job.request.seq}: {exc}")

    def _complete(self, p: Pending) -> bool:
        senders = {m.sender_id for m, _, _ in p.responses}
        return bool(self.expected) and set(self.expected) <= senders

    def finish(self, job: Pending, now: float) -> None:
        from gevbev_msgs.msg import FusionStats
        from rclpy.serialization import serialize_message

        from gevbev_core.cpm.fusion import fuse
        from gevbev_core.errors import CpmDecodeError
        from gevbev_ros.bridge.arrays import to_seq
        from gevbev_ros.bridge.geometry import header
        from gevbev_ros.bridge.wire import wire_bytes
        from gevbev_ros.meter import stage_two_bytes

        decoded, arrivals, sizes, bad = [], [], [], []
        for (msg, nbytes, arrival_ns), response in zip(job.responses, job.decoded, strict=True):
            if isinstance(response, CpmDecodeError):
                bad.append(f"response from {msg.sender_id!r}: {response}")
                continue
            decoded.append(response)
            arrivals.append(arrival_ns)
            sizes.append((msg, nbytes))
        invalid = len(bad)
        result = fuse(
            job.request,
            job.ego_road,
            job.ego_object,
            decoded,
            arrival_ns=arrivals,
            expected_senders=self.expected,
        )
        primary = job.mode == self.params.modes[0]
        if primary:
            self.publish_fused(job, result)
        latency_ms = 1000 * (time.monotonic() - job.published)
        # the fused map is out: boxes, logs, IoU and stats do not delay it
        rows = [sizes[i] for i in result.stats.used_index]  # (message, bytes) of the fused
        if primary:
            t_ego_inv = np.linalg.inv(job.request.t_map_from_ego)
            fused_from = [  # (message, T_ego_from_sender) of the fused responses
                (sizes[i][0], t_ego_inv @ decoded[i].t_map_from_sender)
                for i in result.stats.used_index
            ]
            try:  # the boxes are their own output: a failure there keeps the stats below
                self.publish_fused_boxes(job, fused_from)
            except Exception as exc:
                self.counters.add("failed_box_fusions")
                self.log.error(f"boxes of request {job.request.seq}: {exc}")
        for line in bad:
            self.log.warning(line)
        self.counters.add("responses_late", result.stats.late)
        self.counters.add("responses_invalid", invalid + result.stats.invalid)
        self.counters.add("responses_fused", result.stats.used)
        self.latencies.append(latency_ms)
        iou = self.ious(job, result)
        stats = FusionStats(
            header=header(job.stamp_ns, f"cav_{self.params.ego_id}/lidar"),
            ego_id=self.params.ego_id,
            request_seq=job.request.seq,
            mode=job.mode,
            strategy=int(job.request.strategy),
            u_threshold=float(job.request.u_threshold),
            road_requested=int(job.request.road_mask.sum()),
            object_requested=int(job.request.object_mask.sum()),
            senders=[m.sender_id for m, _ in rows],
            response_bytes=to_seq(np.array([b for _, b in rows]), np.uint32),
            road_bytes=to_seq(
                np.array([len(serialize_message(m.road)) - 4 for m, _ in rows]), np.uint32
            ),
            object_bytes=to_seq(
                np.array([len(serialize_message(m.object)) - 4 for m, _ in rows]), np.uint32
            ),
            road_cells=to_seq(np.array([m.road.num_cells for m, _ in rows]), np.uint32),
            object_cells=to_seq(np.array([m.object.num_cells for m, _ in rows]), np.uint32),
            stage_two_bytes=to_seq(np.array([stage_two_bytes(m) for m, _ in rows]), np.uint32),
            keypoints_used=job.keypoints_used,
            boxes_refined=job.boxes_refined,
            responses_late=result.stats.late,
            responses_invalid=invalid + result.stats.invalid,
            missing=list(result.stats.missing),
            latency_ms=latency_ms,
            **iou,
        )
        self.pub_stats.publish(wire_bytes(stats))

    def publish_fused(self, job: Pending, result: Any) -> None:
        from gevbev_msgs.msg import EvidentialMap

        from gevbev_ros.bridge.arrays import to_seq
        from gevbev_ros.bridge.evidential import grid_to_msg
        from gevbev_ros.bridge.geometry import header, pose_from_matrix
        from gevbev_ros.bridge.wire import wire_bytes

        frame = f"cav_{self.params.ego_id}/lidar"
        msg = EvidentialMap(
            header=header(job.stamp_ns, frame),
            cav_id="fused",
            sensor_pose=pose_from_matrix(job.request.t_map_from_ego),
            grid=grid_to_msg(self.grid),
        )
        for name, layer in (("road", result.road), ("object", result.object)):
            part = getattr(msg, name)
            part.layer = 0 if name == "road" else 1
            part.nu = 2.0
            cells = np.flatnonzero(layer.observed).astype(np.uint32)
            part.cell_index = to_seq(cells, np.uint32)
            part.cell_evidence = to_seq(layer.evidence[cells].ravel(), np.float32)
        self.pub_fused.publish(wire_bytes(msg))

    def publish_fused_boxes(self, job: Pending, responses: list[tuple[Any, np.ndarray]]) -> None:
        """Late fusion of the ego's stage-one boxes of this frame and of the proposals inside
        `responses` ((message, T_ego_from_sender) of the responses whose evidence fuse()
        used), then stage two: refined with the keypoints of the ego and of those responses."""
        from gevbev_core.boxes.ego import drop_ego, drop_ego_per_cav
        from gevbev_core.data.types import Boxes3D
        from gevbev_core.errors import CpmDecodeError
        from gevbev_core.model.det_head import late_fusion
        from gevbev_ros.bridge.boxes import to_box_array
        from gevbev_ros.bridge.cpm import proposals_from_msg
        from gevbev_ros.bridge.wire import wire_bytes

        frame = f"cav_{self.params.ego_id}/lidar"
        boxes, scores, transforms = [], [], []
        own = self.ego_proposals
        if own is not None and own[0] == job.stamp_ns:
            boxes.append(own[1].data)
            scores.append(own[2])
            transforms.append(np.eye(4))
        for msg, t in responses:
            try:
                b, sc = proposals_from_msg(msg)
            except CpmDecodeError as exc:
                self.counters.add("bad_proposals")
                self.log.error(f"proposals from {msg.sender_id!r}: {exc}")
                continue
            boxes.append(b)
            scores.append(sc)
            transforms.append(t)
        if not boxes:
            return
        # the ego's own car, as the cooperative CAVs see it, is not an object of its scene
        boxes, scores = drop_ego_per_cav(boxes, scores, transforms, self.ego_box)
        fused = late_fusion(boxes, scores, transforms)
        out_boxes, out_scores = fused.boxes, fused.scores
        if self.roi_head is not None:
            kp = self.keypoints_for(job, frame, responses)
            refined = self.roi_head.refine(fused.boxes, fused.scores, kp)
            out_boxes, out_scores = drop_ego(refined.boxes, refined.scores, self.ego_box)
            job.keypoints_used, job.boxes_refined = len(kp), int(refined.refined.sum())
        out = Boxes3D(out_boxes, frame)
        self.pub_boxes.publish(wire_bytes(to_box_array(out, job.stamp_ns, out_scores)))

    def keypoints_for(
        self, job: Pending, frame: str, responses: list[tuple[Any, np.ndarray]]
    ) -> Any:
        """The ego's own keypoints of the frame and those of the fused responses that carry a
        stage-two part, in the ego frame (stage-two input)."""
        from gevbev_core.errors import CpmDecodeError
        from gevbev_core.model.keypoints import Keypoints
        from gevbev_ros.bridge.cpm import keypoints_from_msg

        assert self.roi_head is not None
        channels = self.roi_head.config.keypoint_channels
        with self.lock:
            own = self.ego_keypoints.get(job.stamp_ns)
        parts = []
        if own is None:
            self.counters.add("ego_keypoints_missing")
        elif own.channels != channels:
            self.counters.add("bad_keypoints")
            self.log.error(f"own keypoints have {own.channels} features, the head {channels}")
        else:
            parts.append(Keypoints(own.xyz, own.features, frame))
        for msg, t in responses:
            if not (len(msg.keypoint_xyz) or len(msg.keypoint_packed)):
                continue  # no stage-two part (not asked for, or the sender has no stage two)
            try:
                xyz, feats = keypoints_from_msg(msg, channels=channels)
            except (CpmDecodeError, ValueError) as exc:
                self.counters.add("bad_keypoints")
                self.log.error(f"keypoints from {msg.sender_id!r}: {exc}")
                continue
            parts.append(Keypoints(xyz, feats, msg.header.frame_id).transformed(t, frame))
        return Keypoints.concat(parts, frame, channels)

    def ious(self, job: Pending, result: Any) -> dict[str, float]:
        """Fused and ego-only IoU_all (%) per layer against /gt/road and /gt/objects (objects:
        the ego's footprint cells left out, prediction and GT alike)."""
        nan = float("nan")
        out = {
            "iou_road": nan,
            "iou_object": nan,
            "iou_road_ego_only": nan,
            "iou_object_ego_only": nan,
        }
        gts = self.ground_truth(job)
        for name, gt in gts.items():
            fused = getattr(result, name)
            ego = job.ego_road if name == "road" else job.ego_object
            pos_f = fused.observed & (fused.p[:, 0] > fused.p[:, 1])
            e = ego.evidence
            pos_e = ego.observed & (e[:, 0] > e[:, 1])
            keep = ~self.ego_cells if name == "object" else np.ones(len(gt), bool)
            out[f"iou_{name}"] = _iou(pos_f[keep], gt[keep])
            out[f"iou_{name}_ego_only"] = _iou(pos_e[keep], gt[keep])
        return out

    def ground_truth(self, job: Pending) -> dict[str, np.ndarray]:
        """GT masks on the grid for the job's frame, computed once for all request modes."""
        from gevbev_core.boxes.ops import points_in_any_box

        cached = self.gt_cache.get(job.stamp_ns)
        if cached is not None:
            return cached
        gts: dict[str, np.ndarray] = {}
        if self.hd_map is not None:
            gts["road"] = self.road_cells(job.stamp_ns, job.request.t_map_from_ego)
        with self.lock:
            boxes = self.gt_boxes.get(job.stamp_ns)
        if boxes is not None:
            ego_boxes = boxes.transformed(np.linalg.inv(job.request.t_map_from_ego), "ego")
            keep = np.linalg.norm(ego_boxes.data[:, :2], axis=1) > 1.0  # the ego's own box
            gts["object"] = points_in_any_box(self.cell_centers, ego_boxes.data[keep])
        if len(gts) == 2:  # complete: keep for the other modes of this frame
            self.gt_cache = {job.stamp_ns: gts}
        return gts

    def summary(self, publish: bool = True) -> None:
        lat = self.latencies[-200:]
        p50 = float(np.median(lat)) if lat else float("nan")
        values = dict(self.counters.values)
        self.log.info(f"ego {self.params.ego_id}: median latency {p50:.1f} ms, counters {values}")
        if not publish:
            return
        self.pub_diag.publish(
            self.counters.diagnostics(
                f"gevbev/ego_node/{self.params.ego_id}",
                self.params.ego_id,
                f"median request -> fused latency {p50:.1f} ms",
                median_latency_ms=f"{p50:.1f}",
            )
        )


def _iou(pred: np.ndarray, gt: np.ndarray) -> float:
    union = int((pred | gt).sum())
    return float("nan") if union == 0 else 100.0 * int((pred & gt).sum()) / union


def main(argv: Sequence[str] | None = None) -> int:
    apply_ros_environment()
    import rclpy

    from gevbev_ros.params import declare
    from gevbev_ros.spin import until_shutdown

    rclpy.init(args=list(argv) if argv is not None else sys.argv)
    node = rclpy.create_node("ego_node")
    try:
        ego = EgoNode(node, declare(node, EgoNodeParams))
    except Exception as exc:
        node.get_logger().fatal(f"cannot start: {exc}")
        node.destroy_node()
        rclpy.try_shutdown()
        return 2
    print(f"ego_node {ego.params.ego_id}: ready", flush=True)
    try:
        with until_shutdown(node):
            rclpy.spin(node)
    finally:
        ego.summary(publish=False)  # the context may already be shut down (Ctrl-C)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
