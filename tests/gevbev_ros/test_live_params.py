"""Live parameters through a parameter client: u_ego and deadline_ms change the ego's next
request, u_coop and the encodings are validated and taken by the cav_node; load-time
parameters are read-only; a rejected value leaves the old one."""

from __future__ import annotations

import signal
import time
from typing import Any

import numpy as np
import pytest
import rclpy
from gevbev_msgs.msg import CpmRequest, EvidentialMap, FusionStats
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter, parameter_value_to_python
from rclpy.parameter_client import AsyncParameterClient

from gevbev_ros.bridge.evidential import map_to_msg
from gevbev_ros.bridge.msgtypes import default_qos
from gevbev_ros.bridge.wire import wire_bytes
from gevbev_ros.topics import cav_remaps, ego_remaps, node_arguments, vehicle_namespace

from .ego_output_driver import GRID, T0, T_MAP_FROM_EGO, field


def _set(node: Any, client: AsyncParameterClient, **values: object) -> list[Any]:
    """SetParametersResult of each value, in order."""
    future = client.set_parameters([Parameter(k, value=v) for k, v in values.items()])
    node.executor.spin_until_future_complete(future, timeout_sec=30)
    assert future.done(), "set_parameters timed out"
    return list(future.result().results)


def _get(node: Any, client: AsyncParameterClient, name: str) -> object:
    future = client.get_parameters([name])
    node.executor.spin_until_future_complete(future, timeout_sec=30)
    assert future.done(), "get_parameters timed out"
    return parameter_value_to_python(future.result().values[0])


@pytest.mark.ros
def test_live_parameters_change_the_running_nodes(spawn, ros_env, monkeypatch, checkpoint) -> None:
    for key, value in ros_env.items():
        monkeypatch.setenv(key, value)
    ego_args = node_arguments(
        namespace=vehicle_namespace("77"),
        remaps=ego_remaps("77", ["88"], ["cpm_all"]),
        params={
            "ego_id": "77", "cavs": ["88"], "modes": ["cpm_all"], "stage_two": False,
            "grid_extent": 20.0, "deadline_ms": 5000.0,
        },
    )  # fmt: skip
    ego = spawn("-m", "gevbev_ros.nodes.ego_node", *ego_args)
    cav_args = node_arguments(
        namespace=vehicle_namespace("66"),
        remaps=cav_remaps("66"),
        params={"cav_id": "66", "checkpoint": checkpoint, "threads": 1},
    )
    cav = spawn("-m", "gevbev_ros.nodes.cav_node", *cav_args)
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("param_probe", context=context)
    executor = SingleThreadedExecutor(context=context)  # node.executor: a weak reference
    executor.add_node(node)
    try:
        rel = default_qos("gevbev_msgs/msg/EvidentialMap", "")
        requests: list[tuple[CpmRequest, int]] = []
        stats: list[FusionStats] = []
        node.create_subscription(
            CpmRequest, "/cpm/request", lambda m: requests.append((m, time.time_ns())), rel
        )
        node.create_subscription(FusionStats, "/ego/stats", stats.append, rel)
        map_pub = node.create_publisher(EvidentialMap, "/cav_77/evidential_map", rel)
        ego_client = AsyncParameterClient(node, "/cav_77/ego_node")
        cav_client = AsyncParameterClient(node, "/cav_66/cav_node")
        for client in (ego_client, cav_client):
            assert client.wait_for_services(timeout_sec=90), "no parameter services"

        # ego_node: refused sets leave the values; accepted ones shape the next request
        bad_range, read_only, fine = _set(
            node, ego_client, u_ego=1.5, grid_extent=30.0, deadline_ms=200.0
        )
        assert not bad_range.successful and not read_only.successful and fine.successful
        assert "read-only" in read_only.reason
        assert _get(node, ego_client, "u_ego") == 0.5
        (ok,) = _set(node, ego_client, u_ego=0.2)
        assert ok.successful and _get(node, ego_client, "u_ego") == 0.2

        rng = np.random.default_rng(3)
        frame = "cav_77/lidar"
        road, obj = field(rng, frame), field(rng, frame)

        def frame_out(k: int) -> tuple[CpmRequest, int, FusionStats]:
            map_pub.publish(
                wire_bytes(
                    map_to_msg(
                        "77",
                        T0 + k,
                        t_map_from_sensor=T_MAP_FROM_EGO,
                        grid=GRID,
                        road=road,
                        obj=obj,
                    )
                )
            )
            end = time.monotonic() + 30
            while len(stats) <= k and time.monotonic() < end:
                node.executor.spin_once(timeout_sec=0.05)
            assert len(stats) > k, f"no fused map of frame {k} (deadline not live?)"
            return (*requests[k], stats[k])

        end = time.monotonic() + 30
        while not map_pub.get_subscription_count() and time.monotonic() < end:
            node.executor.spin_once(timeout_sec=0.05)
        request, _, stat = frame_out(0)
        assert request.u_threshold == pytest.approx(0.2)
        # 88 never answers: the map comes out at the live 200 ms deadline, not at 5000 ms
        assert 200.0 <= stat.latency_ms < 2000.0, stat.latency_ms
        (ok1, ok2) = _set(node, ego_client, u_ego=0.9, deadline_ms=60.0)
        assert ok1.successful and ok2.successful
        request2, _, stat2 = frame_out(1)
        assert request2.u_threshold == pytest.approx(0.9)
        assert stat2.road_requested < stat.road_requested  # fewer cells are that uncertain
        assert 60.0 <= stat2.latency_ms < 200.0 + 1000.0

        # cav_node: the encodings' choices are checked, read-only ones refused
        bad, enc, u, ckpt = _set(
            node, cav_client, cpm_encoding="zstd", keypoint_encoding="float32", u_coop=0.3,
            checkpoint="other.pt",
        )  # fmt: skip
        assert not bad.successful and "cpm_encoding must be one of compact | float32" in bad.reason
        assert enc.successful and u.successful
        assert not ckpt.successful and "read-only" in ckpt.reason
        assert _get(node, cav_client, "cpm_encoding") == "compact"
        assert _get(node, cav_client, "u_coop") == pytest.approx(0.3)
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    outs = []
    for proc in (cav, ego):
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 0, out
        outs.append(out)
    assert "parameter u_coop := 0.3" in outs[0] and "keypoint_encoding := float32" in outs[0]
    assert "parameter deadline_ms := 60.0" in outs[1]
