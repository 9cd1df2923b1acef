"""gt_monitor: scores the ego's fused maps against the ground truth (research runs only).

Production nodes need no ground truth; this one reads it from the bag's /gt topics and
publishes one MapEvaluation per fused map: IoU_all of the fused map and of the ego's own map
alone, per layer, on the ego's grid; the ego's own car's cells are not scored in the object
layer, prediction and ground truth alike (gevbev_core.boxes.ego, the evaluation's rule).
A fused map is scored once the ego's own map and the ground truth of its frame are there:
they come from other publishers and may arrive after it (scored at once, such a frame would
lose its ego-only IoU or a layer). After input_wait_s it is scored with what is there,
counted evaluations_incomplete and logged. At exit it prints "gt_monitor final: {json}":
per mode the IoU_all pooled over every scored frame (sum of intersections over sum of unions,
the headline convention of `gevbev eval`) and the mean of the per-frame IoUs beside it.
Topics are private (the demo remaps them):
  in   ~/input/road nav_msgs/OccupancyGrid (latched, "map" frame), ~/input/objects BoxArray
       ("map"), ~/input/ego_map EvidentialMap (the ego's own), ~/input/fused_map/<mode>
       EvidentialMap per request mode (the ego_node's ~/output/by_mode/<mode>/fused_map)
  out  ~/output/evaluation gevbev_msgs/MapEvaluation
"""

from __future__ import annotations

import sys
import time
from collections import OrderedDict
from collections.abc import Sequence
from typing import Any

import numpy as np

from gevbev_ros.node_params import GtMonitorParams
from gevbev_ros.params import Counters
from gevbev_ros.spin import preload, report_on_exit, run_node

#: what the callbacks import (preload: imported before "ready")
CALLBACK_MODULES = (
    "gevbev_ros.bridge.evidential", "gevbev_core.eval.grids", "gevbev_core.metrics.bev",
)  # fmt: skip


class GtMonitor:
    def __init__(self, node: Any, params: GtMonitorParams) -> None:
        from gevbev_msgs.msg import BoxArray, EvidentialMap, MapEvaluation
        from nav_msgs.msg import OccupancyGrid

        from gevbev_core.boxes.ego import ego_cells
        from gevbev_core.data.types import GridSpec
        from gevbev_ros.bridge.msgtypes import default_qos

        preload(*CALLBACK_MODULES)
        if not params.ego_id:
            raise ValueError("gt_monitor: parameter ego_id is required (e.g. -p ego_id:=641)")
        self.node, self.params, self.log = node, params, node.get_logger()
        self.grid = GridSpec.centered(params.grid_extent, params.grid_resolution)
        # the ego's own car: its cells are not scored in the object layer (boxes.ego)
        self.scored = {
            "road": None,
            "object": ~ego_cells(self.grid.cell_centers(), params.ego_box()),
        }
        self.counters = Counters()
        self.pooled: dict[tuple[str, str], Any] = {}  # (mode, MapEvaluation field) -> meter
        self.road: Any = None
        self.recent: OrderedDict[tuple[str, int], Any] = OrderedDict()  # (kind, stamp) -> value
        # fused maps waiting for their frame's inputs: (mode, stamp) -> (header, MapData, since)
        self.waiting: OrderedDict[tuple[str, int], tuple[Any, Any, float]] = OrderedDict()
        rel = default_qos("gevbev_msgs/msg/MapEvaluation", "")
        self.pub = node.create_publisher(MapEvaluation, "~/output/evaluation", rel)
        sub = node.create_subscription
        sub(
            OccupancyGrid,
            "~/input/road",
            self.on_road,
            default_qos("nav_msgs/msg/OccupancyGrid", ""),
        )
        sub(BoxArray, "~/input/objects", self.on_objects, rel)
        sub(EvidentialMap, "~/input/ego_map", self.on_ego_map, rel)
        for mode in params.modes:
            sub(EvidentialMap, f"~/input/fused_map/{mode}", self.on_fused(mode), rel)
        node.create_timer(0.25, self.flush)  # the waits that run out

    def keep(self, kind: str, stamp_ns: int, value: Any) -> None:
        self.recent[(kind, stamp_ns)] = value
        while len(self.recent) > 30:
            self.recent.popitem(last=False)

    def on_road(self, msg: Any) -> None:
        from gevbev_ros.bridge.grid import occupancy_grid_to_raster

        try:
            self.road = occupancy_grid_to_raster(msg)
        except ValueError as exc:
            self.counters.add("bad_road")
            self.log.error(f"road: {exc}")
        self.flush()

    def on_objects(self, msg: Any) -> None:
        from gevbev_ros.bridge.boxes import from_box_array
        from gevbev_ros.bridge.geometry import ns_from_time

        try:
            self.keep("objects", ns_from_time(msg.header.stamp), from_box_array(msg)[0])
        except ValueError as exc:
            self.counters.add("bad_objects")
            self.log.error(f"objects: {exc}")
        self.flush()

    def on_ego_map(self, msg: Any) -> None:
        from gevbev_ros.bridge.evidential import map_from_msg

        try:
            data = map_from_msg(msg)  # drawn on the grid when scored, not while CAVs answer
            self.keep("ego", data.stamp_ns, data)
        except Exception as exc:
            self.counters.add("bad_ego_map")
            self.log.error(f"ego map: {exc}")
        self.flush()

    def on_fused(self, mode: str) -> Any:
        def callback(msg: Any) -> None:
            from gevbev_ros.bridge.evidential import map_from_msg

            try:
                data = map_from_msg(msg)
            except Exception as exc:
                self.counters.add("failed_evaluations")
                self.log.error(f"fused map ({mode}): {exc}")
                return
            self.waiting[(mode, data.stamp_ns)] = (msg.header, data, time.monotonic())
            self.flush()

        return callback

    def lacking(self, stamp_ns: int) -> list[str]:
        """The inputs a fused map of frame stamp_ns is still waiting for."""
        out = [] if self.road is not None else ["road"]
        return out + [k for k in ("objects", "ego") if (k, stamp_ns) not in self.recent]

    def flush(self) -> None:
        """Score every waiting fused map whose inputs are there, and those that waited
        input_wait_s with what is there (counted, logged)."""
        now = time.monotonic()
        for (mode, stamp), (header, data, since) in list(self.waiting.items()):
            lacking = self.lacking(stamp)
            if lacking and now - since < self.params.input_wait_s:
                continue
            del self.waiting[(mode, stamp)]
            if lacking:
                self.counters.add("evaluations_incomplete")
                self.log.warning(
                    f"fused map ({mode}) {stamp}: scored without {', '.join(lacking)} after "
                    f"{self.params.input_wait_s:.1f} s"
                )
            try:
                self.evaluate(mode, header, data)
            except Exception as exc:
                self.counters.add("failed_evaluations")
                self.log.error(f"fused map ({mode}) {stamp}: {exc}")

    def truth(self, stamp_ns: int, t_map_from_ego: np.ndarray) -> dict[str, np.ndarray]:
        """GT masks bool[H*W] on the grid: road from the HD map, objects inside GT boxes."""
        from gevbev_core.cpm.select import road_cells_in_frame
        from gevbev_core.eval.grids import object_gt

        gts = {}
        if self.road is not None:
            gts["road"] = road_cells_in_frame(self.road, self.grid, t_map_from_ego)
        boxes = self.recent.get(("objects", stamp_ns))
        if boxes is not None:
            ego_boxes = boxes.transformed(np.linalg.inv(t_map_from_ego), "ego").data
            keep = np.linalg.norm(ego_boxes[:, :2], axis=1) > 1.0  # the ego's own box
            gts["object"] = object_gt(ego_boxes[keep], self.grid)
        return gts

    def ego_layers(self, stamp_ns: int) -> dict[str, Any]:
        """The ego's own map of a frame on the grid, per layer ({} if it never came); drawn
        once, for the first mode scored."""
        key = ("ego", stamp_ns)
        own = self.recent.get(key)
        if own is None:
            return {}
        if not isinstance(own, dict):
            try:
                own = dict(zip(("road", "object"), own.on_grid(self.grid), strict=True))
            except Exception as exc:  # the fused map is still scored, without ego-only IoUs
                self.counters.add("bad_ego_map")
                self.log.error(f"ego map {stamp_ns}: {exc}")
                own = {}
            self.recent[key] = own
        return own

    def evaluate(self, mode: str, header: Any, data: Any) -> None:
        """Publish the MapEvaluation of one fused map (MapData, its message's header)."""
        from gevbev_msgs.msg import MapEvaluation

        from gevbev_core.metrics.bev import BevIouMeter, positive_prediction
        from gevbev_ros.bridge.wire import wire_bytes

        fused = dict(zip(("road", "object"), data.on_grid(self.grid), strict=True))
        ego = self.ego_layers(data.stamp_ns)
        iou: dict[str, float] = {}
        for name, gt in self.truth(data.stamp_ns, data.t_map_from_sensor).items():
            for key, layers in ((f"iou_{name}", fused), (f"iou_{name}_ego_only", ego)):
                if name in layers:
                    ev, keep = layers[name], self.scored[name]
                    pos, obs = positive_prediction(ev.probs_uncertainty[0]), ev.observed
                    if keep is not None:
                        pos, gt_k, obs = pos[keep], gt[keep], obs[keep]
                    else:
                        gt_k = gt
                    meter = BevIouMeter()
                    meter.add(pos, gt_k, obs)
                    iou[key] = 100.0 * meter.result().iou_all
                    # the frame's counts, once, into the pooled meter too
                    self.pooled.setdefault((mode, key), BevIouMeter()).counts += meter.counts
        out = MapEvaluation(header=header, ego_id=self.params.ego_id, mode=mode)
        for key in ("iou_road", "iou_object", "iou_road_ego_only", "iou_object_ego_only"):
            setattr(out, key, iou.get(key, float("nan")))
        self.pub.publish(wire_bytes(out))
        self.counters.add("evaluations")

    def final(self) -> dict[str, Any]:
        """{iou_all, iou_all_frame_mean: {mode: {field: %}}, frames: {mode: {field: n}},
        counters}: every scored frame pooled, and the per-frame mean beside it."""
        out: dict[str, Any] = {"iou_all": {}, "iou_all_frame_mean": {}, "frames": {}}
        for (mode, key), meter in sorted(self.pooled.items()):
            r = meter.result()
            out["iou_all"].setdefault(mode, {})[key] = 100.0 * r.iou_all
            out["iou_all_frame_mean"].setdefault(mode, {})[key] = 100.0 * r.iou_all_frame_mean
            out["frames"].setdefault(mode, {})[key] = r.frames
        out["counters"] = dict(self.counters.values)
        return out


def main(argv: Sequence[str] | None = None) -> int:
    from gevbev_ros.params import declare

    def build(node: Any) -> GtMonitor:
        return GtMonitor(node, declare(node, GtMonitorParams))

    return run_node("gt_monitor", build, argv, on_exit=report_on_exit("gt_monitor"))


if __name__ == "__main__":
    sys.exit(main())
