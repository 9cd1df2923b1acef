"""ego_node: requests CPMs where the ego is uncertain, fuses the answers, publishes the result.

Per ego map and request mode (cpm_all, cpm_road: only HD-map road cells, share_all: every
cell) it publishes a CpmRequest, collects the answers until every listed CAV answered or the
deadline passed (default 50 ms), fuses them and publishes the fused map (the first mode's),
the late-fused boxes refined by stage two, and FusionStats per mode. The logic is
gevbev_core.cooperative's (EgoSession: planning, the pending table, fusion, byte budgets;
fuse_boxes); fusion runs on a worker thread (gevbev_ros.ego_fusion). Topics are private (the
demo remaps them, docs/dataflow.md):
  in   ~/input/evidential_map (the ego's own cav_node), ~/input/proposals, ~/input/keypoints,
       ~/input/hd_map nav_msgs/OccupancyGrid (latched), ~/input/cpm_response/cav_<id> per CAV
  out  ~/output/cpm_request, ~/output/fused_map, ~/output/fused_boxes, ~/output/stats,
       ~/output/by_mode/<mode>/fused_map (only when subscribed), /diagnostics; for viewers,
       when subscribed: ~/output/viewer/road_confidence, ~/output/viewer/road_uncertainty
       (OccupancyGrid of the fused road layer, percent, -1 unobserved), ~/output/viewer/boxes
       (MarkerArray of the fused boxes)
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import Any

from gevbev_core.cooperative import BoxFusion, EgoSession, OwnShares
from gevbev_core.data.types import GridSpec
from gevbev_core.trust import Gate
from gevbev_ros.alarm import Alarm
from gevbev_ros.bridge.boxes import from_box_array
from gevbev_ros.bridge.cpm import arrival_from_msg, request_to_msg
from gevbev_ros.bridge.evidential import ego_view_from_msg
from gevbev_ros.bridge.geometry import ns_from_time
from gevbev_ros.bridge.grid import occupancy_grid_to_raster
from gevbev_ros.bridge.keypoints import keypoints_from_pointcloud2
from gevbev_ros.bridge.msgtypes import cpm_qos, default_qos, received_ns
from gevbev_ros.bridge.security import RESPONSE_DEPTH, Draining, receive, sign_to_wire
from gevbev_ros.diagnostics import Health, Reporter
from gevbev_ros.ego_fusion import EgoFusion
from gevbev_ros.inputs import Decoder
from gevbev_ros.node_params import EgoNodeParams
from gevbev_ros.outputs import EgoOutputs
from gevbev_ros.params import Counters, declare, watch_live
from gevbev_ros.spin import report_on_exit, run_node
from gevbev_ros.weights import load_roi_head

#: counters whose growth makes /diagnostics WARN
WARN_ON = (
    "responses_late", "responses_missing", "responses_unmatched", "responses_invalid",
    "undecodable_responses", "failed_maps", "failed_fusions", "failed_box_fusions",
    "bad_hd_map", "bad_proposals", "bad_keypoints", "ego_keypoints_missing",
)  # fmt: skip


class EgoNode:
    def __init__(self, node: Any, params: EgoNodeParams) -> None:
        from gevbev_msgs.msg import BoxArray, CpmRequest, CpmResponse, EvidentialMap
        from nav_msgs.msg import OccupancyGrid
        from sensor_msgs.msg import PointCloud2

        if not params.ego_id:
            raise ValueError("ego_node: parameter ego_id is required (e.g. -p ego_id:=641)")
        self.node, self.params, self.log = node, params, node.get_logger()
        self.gate = Gate.open(params.security, params.keys_dir, params.ego_id)
        self.grid = GridSpec.centered(params.grid_extent, params.grid_resolution)
        self.frame_id = f"cav_{params.ego_id}/lidar"
        self.roi_head = head = load_roi_head(params.checkpoint) if params.stage_two else None
        if params.stage_two and head is None:
            self.log.warning("stage_two: the checkpoint has no RoI head; boxes stay stage one")
        self.channels = head.config.keypoint_channels if head else None
        self.session = EgoSession(
            params.ego_id, params.cavs, params.modes, u_ego=params.u_ego,
            deadline_ms=params.deadline_ms, stage_two=self.roi_head is not None,
            adaptive_budget=params.adaptive_budget, link_rate_mbit=params.link_rate_mbit,
        )  # fmt: skip
        self.counters = Counters()
        self.decoded = Decoder(self.counters, self.log)
        health = Health(["evidential_map"], WARN_ON, stale_s=params.input_timeout)
        self.health = Reporter(node, health, f"gevbev/ego_node/{params.ego_id}", params.ego_id)
        self.hd_map: Any = None
        self.own = OwnShares()  # the ego's own proposals and keypoints, by frame
        self.response_class = CpmResponse
        cpm = cpm_qos(params.cpm_reliability, params.deadline_ms)
        self.pub_request = node.create_publisher(CpmRequest, "~/output/cpm_request", cpm)
        out = EgoOutputs(node, params.modes, grid=self.grid, frame_id=self.frame_id)
        # the ego's own car is dropped from the fused boxes
        boxes = BoxFusion(
            self.frame_id, head.refine if head else None, self.channels, params.ego_box()
        )
        self.fusion = EgoFusion(
            self.session, out, boxes, self.own, counters=self.counters, log=self.log,
            now_ns=self.now_ns, rejected=self.gate.rejected.total,
        )  # fmt: skip
        rel = default_qos("gevbev_msgs/msg/CpmRequest", "")
        sub = node.create_subscription
        sub(EvidentialMap, "~/input/evidential_map", self.on_map, rel)
        latched = default_qos("nav_msgs/msg/OccupancyGrid", "/gt/road")
        sub(OccupancyGrid, "~/input/hd_map", self.on_hd_map, latched)
        sub(BoxArray, "~/input/proposals", self.on_proposals, rel)
        if self.roi_head is not None:
            sub(PointCloud2, "~/input/keypoints", self.on_keypoints, rel)
        # deep reader queues against floods (docs/security.md), no lifespan (a late answer is
        # still counted late); the lifespan and KEEP_LAST 4 are the writers'
        deep = cpm_qos(params.cpm_reliability, depth=RESPONSE_DEPTH)
        self.responses = [
            Draining(node, CpmResponse, f"~/input/cpm_response/cav_{c}", self.on_response, deep)
            for c in self.session.expected
        ]
        self.alarm = Alarm(node, self.check_deadlines)  # at the next open request's deadline
        node.create_timer(params.summary_period, self.summary)
        watch_live(node, EgoNodeParams, self.set_live)

    def set_live(self, name: str, value: Any) -> None:
        """A live parameter changed (u_ego, deadline_ms): the next request uses it."""
        if name == "u_ego":
            self.session.set_u_ego(value)
        elif name == "deadline_ms":
            self.session.set_deadline_ms(value)
        self.log.info(f"parameter {name} := {value}")

    def now_ns(self) -> int:
        return int(self.node.get_clock().now().nanoseconds)

    # ------------------------------------------------------------------ inputs
    def on_hd_map(self, msg: Any) -> None:
        raster = self.decoded(occupancy_grid_to_raster, msg, "bad_hd_map", "hd_map")
        if raster is not None:
            self.hd_map = raster
            self.counters.add("hd_maps")

    def on_proposals(self, msg: Any) -> None:
        got = self.decoded(from_box_array, msg, "bad_proposals", "own proposals")
        if got is not None:
            self.counters.add("own_proposals")
            self.own.add_proposals(ns_from_time(msg.header.stamp), got[0].data, got[1])

    def on_keypoints(self, msg: Any) -> None:
        keypoints = self.decoded(keypoints_from_pointcloud2, msg, "bad_keypoints", "own keypoints")
        if keypoints is not None:
            self.counters.add("own_keypoints")
            self.own.add_keypoints(ns_from_time(msg.header.stamp), keypoints)

    def on_map(self, msg: Any) -> None:
        """The ego's own map: one request per mode."""
        self.health.heard("evidential_map")
        stamp = msg.header.stamp
        got = self.decoded(
            lambda m: ego_view_from_msg(m, self.grid, self.hd_map), msg, "failed_maps",
            f"ego map {stamp.sec}.{stamp.nanosec}", errors=(Exception,),
        )  # fmt: skip
        if got is None:
            return
        view, frame_id = got
        self.counters.add("maps")
        for mode, request in self.session.plan(view, self.now_ns()):
            if request is None:
                self.counters.add(f"no_hd_map_for_{mode.value}")
                continue
            self.pub_request.publish(sign_to_wire(request_to_msg(request, frame_id), self.gate))
            self.counters.add(f"requests_{mode.value}")
        self.alarm.arm(self.session.next_deadline_ns())

    def not_ours(self, sender_id: str, key: tuple[object, ...]) -> bool:
        """A response to another ego: neither checked nor decoded."""
        return key[0] != self.params.ego_id

    def on_response(self, raw: bytes, info: Any) -> None:
        # when DDS received it, not when this callback ran: a late answer is late by its stamp
        arrival_ns = received_ns(info, self.now_ns())
        msg = receive(
            raw, self.response_class, self.gate, self.counters, skip=self.not_ours, log=self.log
        )
        if msg is None:
            return
        seq = int(msg.request_seq)
        # decoded now, while the other answers are on their way
        arrival = arrival_from_msg(
            msg, self.session.request(seq), len(raw), arrival_ns, info,
            keypoint_channels=self.channels,
        )  # fmt: skip
        admitted = self.session.admit(seq, arrival, check=self.gate.plausible)
        verdict = admitted.verdict(arrival_ns)
        if verdict is not None:  # refused, late or unmatched
            self.counters.add(verdict[0])
            self.log.warning(f"response from {msg.sender_id!r} to seq {seq}: {verdict[1]}")
        if admitted.done is not None:  # every expected CAV answered: fuse now
            self.fusion.submit(admitted.done, arrival_ns)

    def check_deadlines(self) -> None:
        for queue in self.responses:  # what DDS received by now counts, callback run or not
            queue.drain()
        now = self.now_ns()
        for pending in self.session.due(now):
            self.fusion.submit(pending, now)
        self.alarm.arm(self.session.next_deadline_ns())

    # ------------------------------------------------------------------ diagnostics
    def summary(self, publish: bool = True) -> None:
        p50 = self.fusion.median_latency_ms()
        self.health.report(
            dict(self.counters.values), f"median request -> fused latency {p50:.1f} ms",
            f"ego {self.params.ego_id}: ", publish=publish, median_latency_ms=f"{p50:.1f}",
        )  # fmt: skip

    def final(self) -> dict[str, Any]:
        return {
            "ego_id": self.params.ego_id,
            "counters": dict(self.counters.values),
            "security": self.gate.summary(),
        }

    def close(self) -> None:
        self.fusion.close()


def main(argv: Sequence[str] | None = None) -> int:
    def build(node: Any) -> EgoNode:
        return EgoNode(node, declare(node, EgoNodeParams))

    return run_node("ego_node", build, argv, on_exit=report_on_exit("ego_node"))


if __name__ == "__main__":
    sys.exit(main())
