"""gt_monitor scores a fused map once the ego's own map and the ground truth of its frame are
there, whichever order they arrive in (a real node in this process, fed through its callbacks,
read back over DDS); after input_wait_s it scores with what is there and counts it."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from gevbev_core.data.types import BevRaster, GridSpec
from gevbev_ros.bridge.arrays import to_seq
from gevbev_ros.bridge.geometry import ns_from_time, time_from_ns
from gevbev_ros.bridge.grid import raster_to_occupancy_grid
from gevbev_ros.node_params import GtMonitorParams
from tests.gevbev_ros.msg_samples import sample

KEYS = ("iou_road", "iou_object", "iou_road_ego_only", "iou_object_ego_only")


@pytest.fixture
def ros(ros_env, monkeypatch) -> Iterator[Any]:
    import rclpy
    from rclpy.context import Context

    for key, value in ros_env.items():
        monkeypatch.setenv(key, value)
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


def _monitor(ctx: Any, name: str, wait_s: float) -> tuple[Any, list[Any], Any]:
    """A GtMonitor on its own node, the evaluations it publishes (a list filled while the
    executor spins) and the executor."""
    import rclpy
    from gevbev_msgs.msg import MapEvaluation
    from rclpy.executors import SingleThreadedExecutor

    from gevbev_ros.bridge.msgtypes import default_qos
    from gevbev_ros.nodes.gt_monitor import GtMonitor

    node = rclpy.create_node(name, context=ctx)
    monitor = GtMonitor(node, GtMonitorParams(ego_id="641", input_wait_s=wait_s))
    got: list[Any] = []
    qos = default_qos("gevbev_msgs/msg/MapEvaluation", "")
    node.create_subscription(MapEvaluation, f"/{name}/output/evaluation", got.append, qos)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    return monitor, got, executor


def _spin(executor: Any, until: Any, timeout_s: float = 5.0) -> None:
    end = time.monotonic() + timeout_s
    while not until() and time.monotonic() < end:
        executor.spin_once(timeout_sec=0.05)


def _frame(stamp_ns: int) -> tuple[Any, Any, Any]:
    """(ego map = fused map, GT road around its pose, GT objects) of one frame."""
    ego = sample("EvidentialMap")
    ego.header.stamp = time_from_ns(stamp_ns)
    x, y = ego.sensor_pose.position.x, ego.sensor_pose.position.y
    grid = GridSpec(0.4, 500, 500, x - 100.0, y - 100.0)
    mask = np.zeros((500, 500), bool)
    mask[200:300, :] = True  # a 40 m road band across the ego's frame
    road = raster_to_occupancy_grid(BevRaster(mask, grid, "map"), stamp_ns)
    objects = sample("BoxArray")  # nine cars, moved around the ego
    centers = np.random.default_rng(1).uniform(-30, 30, (9, 3)) + np.array([x, y, 0.0])
    objects.centers = to_seq(centers.ravel(), np.float32)
    objects.header.stamp = time_from_ns(stamp_ns)
    objects.header.frame_id = "map"
    return ego, road, objects


@pytest.mark.ros
def test_a_fused_map_waits_for_its_frames_inputs(ros) -> None:
    monitor, got, executor = _monitor(ros, "gt_monitor_wait", wait_s=30.0)
    ego, road, objects = _frame(1_700_000_000_100_000_000)
    fused = ego  # the same evidence: fused and ego-only IoUs must agree
    try:
        monitor.on_fused("cpm_all")(fused)  # first, as when it wins the race
        monitor.on_road(road)
        monitor.on_objects(objects)
        _spin(executor, lambda: bool(got), timeout_s=1.0)
        assert got == [] and len(monitor.waiting) == 1  # the ego's own map is not there yet
        monitor.on_ego_map(ego)
        _spin(executor, lambda: bool(got))
        (evaluation,) = got
        assert ns_from_time(evaluation.header.stamp) == ns_from_time(ego.header.stamp)
        values = {k: getattr(evaluation, k) for k in KEYS}
        assert all(math.isfinite(v) for v in values.values()), values
        assert values["iou_road"] == values["iou_road_ego_only"]
        assert values["iou_object"] == values["iou_object_ego_only"]
        assert monitor.counters.values.get("evaluations_incomplete", 0) == 0
        # a second frame: the final pools both frames' cells, beside the per-frame mean
        ego2, _, objects2 = _frame(1_700_000_000_300_000_000)
        ego2.sensor_pose.position.x += 20.0  # another part of the road band
        monitor.on_objects(objects2)
        monitor.on_ego_map(ego2)
        monitor.on_fused("cpm_all")(ego2)
        _spin(executor, lambda: len(got) == 2)
        final = monitor.final()
        assert final["frames"]["cpm_all"]["iou_road"] == 2
        per_frame = [e.iou_road for e in got]
        mean = final["iou_all_frame_mean"]["cpm_all"]["iou_road"]
        assert mean == pytest.approx(sum(per_frame) / 2, abs=1e-3)  # float32 on the wire
        pooled = final["iou_all"]["cpm_all"]["iou_road"]
        assert min(per_frame) - 1e-3 <= pooled <= max(per_frame) + 1e-3
    finally:
        monitor.node.destroy_node()


@pytest.mark.ros
def test_after_input_wait_it_scores_with_what_is_there(ros) -> None:
    monitor, got, executor = _monitor(ros, "gt_monitor_late", wait_s=0.3)
    ego, road, _ = _frame(1_700_000_000_200_000_000)
    try:
        monitor.on_road(road)
        monitor.on_fused("cpm_all")(ego)  # no ego map, no objects of this frame ever come
        _spin(executor, lambda: bool(got))
        (evaluation,) = got
        assert math.isfinite(evaluation.iou_road)
        for key in ("iou_object", "iou_road_ego_only", "iou_object_ego_only"):
            assert math.isnan(getattr(evaluation, key)), key
        assert monitor.counters.values["evaluations_incomplete"] == 1
        assert not monitor.waiting
    finally:
        monitor.node.destroy_node()
