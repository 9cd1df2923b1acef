"""The nodes' output topics: their publishers and what goes out on them, one class per node.

CavOutputs (cav_node): the evidential map, the stage-one proposals, the keypoints for the
ego's own ego_node, the CPM responses, and the viewer twins (OccupancyGrid layers,
MarkerArray boxes).
EgoOutputs (ego_node): the fused map (the primary mode's, and per mode when subscribed), the
fused boxes, FusionStats and the viewer twins. Viewer twins and per-mode maps are built only
when somebody subscribes. Topic names are private (docs/dataflow.md).
"""

from __future__ import annotations

import time
from typing import Any

from gevbev_core.cooperative import AnswerKind, AnswerTimes
from gevbev_core.data.types import Boxes3D, GridSpec
from gevbev_core.evidential.field import EvidenceField, rasterize_shared
from gevbev_ros.bridge.boxes import box_markers, to_box_array
from gevbev_ros.bridge.evidential import fused_map_to_msg, prediction_messages
from gevbev_ros.bridge.grid import fused_layer_grids
from gevbev_ros.bridge.keypoints import keypoints_to_pointcloud2
from gevbev_ros.bridge.msgtypes import default_qos
from gevbev_ros.bridge.stats import fusion_stats_to_msg
from gevbev_ros.bridge.wire import wire_bytes

__all__ = ["CavOutputs", "EgoOutputs"]

#: the viewer's OccupancyGrid layers, in the order fused_layer_grids / prediction_messages give
VIEWER_LAYERS = ("road_confidence", "road_uncertainty")


def _viewer(node: Any) -> tuple[list[Any], Any]:
    from nav_msgs.msg import OccupancyGrid
    from visualization_msgs.msg import MarkerArray

    grids = [
        node.create_publisher(OccupancyGrid, f"~/output/viewer/{n}", 1) for n in VIEWER_LAYERS
    ]
    return grids, node.create_publisher(MarkerArray, "~/output/viewer/boxes", 1)


def _subscribed(pubs: list[Any]) -> bool:
    return any(p.get_subscription_count() for p in pubs)


class CavOutputs:
    """cav_node's publishers. cav_id, grid: the CAV's map grid in its LiDAR frame `frame_id`;
    with_cells: add the observed-cell raster to the map message; viewer: publish the viewer
    twins (when subscribed); cpm: the responses' QoS, wired by the ResponseEncoder `encoder`;
    what became of each answer is counted in `counters`."""

    def __init__(
        self, node: Any, *, cav_id: str, grid: GridSpec, frame_id: str, with_cells: bool,
        viewer: bool, cpm: Any, encoder: Any, counters: Any, log: Any,
    ) -> None:  # fmt: skip
        from gevbev_msgs.msg import BoxArray, CpmResponse, EvidentialMap
        from sensor_msgs.msg import PointCloud2

        self.cav_id, self.grid, self.frame_id = cav_id, grid, frame_id
        self.with_cells, self.viewer = with_cells, viewer
        rel = default_qos("gevbev_msgs/msg/EvidentialMap", "")
        pub = node.create_publisher
        self.map = pub(EvidentialMap, "~/output/evidential_map", rel)
        self.proposals = pub(BoxArray, "~/output/proposals", rel)
        self.keypoints = pub(PointCloud2, "~/output/keypoints", rel)
        self.responses = pub(CpmResponse, "~/output/cpm_response", cpm)
        self.grids, self.markers = _viewer(node)
        self.encoder, self.counters, self.log = encoder, counters, log
        self.answer_times = AnswerTimes()

    def rasters(self, pred: Any) -> Any:
        """Both layers of Prediction `pred` rasterized on the map grid (rasterize_shared) when
        the map message carries its cells or a viewer is subscribed; else None (also for a
        model without evidence fields). Made once: the map, the viewer and the answers' own-map
        ranking (FrameEvidence.own_rasters) share them."""
        wanted = self.with_cells or (self.viewer and _subscribed(self.grids))
        if not wanted or not all(isinstance(f, EvidenceField) for f in (pred.road, pred.object)):
            return None
        return rasterize_shared([pred.road, pred.object], self.grid)

    def publish(
        self, stamp_ns: int, pose: Any, pred: Any, elapsed: float, rasters: Any = None
    ) -> None:
        """One processed frame (pred: a Prediction, pose: float64[4, 4] map <- LiDAR,
        rasters: what rasters(pred) gave). The stage-two share goes out before the map: the
        ego's ego_node requests on the map and late-fuses its boxes with these once the
        answers are in."""
        if pred.keypoints is not None and self.keypoints.get_subscription_count():
            self.keypoints.publish(wire_bytes(keypoints_to_pointcloud2(pred.keypoints, stamp_ns)))
        boxes = Boxes3D(pred.detections.boxes, self.frame_id)
        self.proposals.publish(wire_bytes(to_box_array(boxes, stamp_ns, pred.detections.scores)))
        msg, grids = prediction_messages(
            pred, self.cav_id, stamp_ns, t_map_from_sensor=pose, grid=self.grid,
            frame_id=self.frame_id, processing_time=elapsed, with_cells=self.with_cells,
            viewer=self.viewer and _subscribed(self.grids), rasters=rasters,
        )  # fmt: skip
        if msg is not None:
            self.map.publish(wire_bytes(msg))
        for pub, grid in zip(self.grids, grids, strict=False):
            pub.publish(grid)
        if self.viewer and self.markers.get_subscription_count():
            self.markers.publish(box_markers(boxes, stamp_ns, "detections", (1, 0.2, 0.2, 0.6)))

    def publish_answers(self, answers: list[Any]) -> None:
        """Publish the responses among the Responder's `answers` (timed in answer_times);
        count every answer by what became of it."""
        counters, encoder = self.counters, self.encoder
        for a in answers:
            if a.kind not in (AnswerKind.ANSWERED, AnswerKind.OLDER_FRAME):
                counters.add(a.kind.value)
                continue
            if a.kind is AnswerKind.OLDER_FRAME:
                counters.add(a.kind.value)
            if a.response is not None and a.response.omitted.any:
                counters.add("responses_cut_to_budget")
            t = time.monotonic()
            try:
                data = encoder.wire(a.request, a.response)
                t_msg = time.monotonic()
                self.responses.publish(data)
            except Exception as exc:
                counters.add("failed_responses")
                self.log.error(f"response to {a.request.ego_id}/{a.request.seq}: {exc}")
                continue
            self.answer_times.record(a, t_msg - t, time.monotonic() - t_msg, len(data))
            counters.add("responses")


class EgoOutputs:
    """ego_node's publishers for request modes `modes`; grid: the ego's map grid in its LiDAR
    frame `frame_id`."""

    def __init__(self, node: Any, modes: Any, *, grid: GridSpec, frame_id: str) -> None:
        from gevbev_msgs.msg import BoxArray, EvidentialMap, FusionStats

        self.grid, self.frame_id = grid, frame_id
        rel = default_qos("gevbev_msgs/msg/CpmRequest", "")
        pub = node.create_publisher
        self.fused = pub(EvidentialMap, "~/output/fused_map", rel)
        self.by_mode = {
            m: pub(EvidentialMap, f"~/output/by_mode/{m}/fused_map", rel) for m in modes
        }
        self.boxes = pub(BoxArray, "~/output/fused_boxes", rel)
        self.stats = pub(FusionStats, "~/output/stats", rel)
        self.grids, self.markers = _viewer(node)

    def publish_map(self, result: Any, pending: Any, primary: bool) -> None:
        """The fused map of `pending` (its FusionResult `result`): on ~/output/fused_map for the
        primary mode, on its mode's topic when subscribed, and the viewer layers."""
        request, by_mode = pending.request, self.by_mode[pending.mode]
        targets = [self.fused] * primary + [by_mode] * (by_mode.get_subscription_count() > 0)
        if targets:
            data = wire_bytes(
                fused_map_to_msg(
                    result, stamp_ns=request.stamp_ns, frame_id=self.frame_id,
                    t_map_from_ego=request.t_map_from_ego, grid=self.grid, nu=pending.ego.nu,
                )
            )  # fmt: skip
            for pub in targets:
                pub.publish(data)
        if primary and _subscribed(self.grids):
            grids = fused_layer_grids(
                result.road, grid=self.grid, frame_id=self.frame_id, stamp_ns=request.stamp_ns
            )
            for pub, grid in zip(self.grids, grids, strict=True):
                pub.publish(grid)

    def publish_stats(self, out: Any, boxes: Any, latency_ms: float, rejected: int) -> None:
        """FusionStats of one closed request (its FusionOutcome `out`, the FusedBoxes or None,
        `rejected` CPMs refused by the security gate so far)."""
        self.stats.publish(
            wire_bytes(fusion_stats_to_msg(out, boxes, latency_ms, self.frame_id, rejected))
        )

    def publish_boxes(self, fused: Any, stamp_ns: int) -> None:
        """The late-fused, refined boxes (FusedBoxes) and their viewer markers."""
        boxes = Boxes3D(fused.boxes, self.frame_id)
        self.boxes.publish(wire_bytes(to_box_array(boxes, stamp_ns, fused.scores)))
        if self.markers.get_subscription_count():
            self.markers.publish(box_markers(boxes, stamp_ns, "fused", (0.1, 0.9, 0.2, 0.6)))
