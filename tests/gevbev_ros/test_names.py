"""Relative names: the nodes' private topics follow __ns, __node and -r remappings."""

from __future__ import annotations

import signal
import time

import pytest
import rclpy
from rclpy.context import Context

from gevbev_ros.topics import (
    cav_remaps,
    ego_remaps,
    monitor_remaps,
    node_arguments,
    vehicle_namespace,
)


def test_the_demo_layout_keeps_the_shared_names() -> None:
    cav = cav_remaps("650")
    assert cav["~/input/points"] == "/cav_650/lidar/points"
    assert cav["~/output/cpm_response"] == "/cav_650/cpm/response"
    assert cav["~/input/cpm_request"] == "/cpm/request"
    ego = ego_remaps("641", ["650", "659"], ["cpm_all"])
    assert ego["~/input/cpm_response/cav_659"] == "/cav_659/cpm/response"
    assert ego["~/output/fused_map"] == "/ego/fused_map"
    assert ego["~/output/cpm_request"] == "/cpm/request"
    mon = monitor_remaps("641", ["cpm_all"])
    assert mon["~/input/fused_map/cpm_all"] == ego["~/output/by_mode/cpm_all/fused_map"]
    args = node_arguments(
        namespace=vehicle_namespace("7"), remaps={"~/a": "/b"}, params={"cavs": ["1"], "x": True}
    )
    assert args == ["--ros-args", "-r", "__ns:=/cav_7", "-r", "~/a:=/b", "-p", "cavs:=['1']",
                    "-p", "x:=true"]  # fmt: skip
    # words YAML would read as booleans stay text: security:=off is not false
    assert node_arguments(params={"security": "off", "id": "641"})[1:] == [
        "-p", "security:='off'", "-p", "id:=641"]  # fmt: skip


def _graph(node: object, name: str, ns: str, timeout: float = 60.0) -> tuple[set, set]:
    """(published topics, subscribed topics) of node `ns/name`, once it shows up."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if (name, ns) in node.get_node_names_and_namespaces():  # type: ignore[attr-defined]
            pubs = node.get_publisher_names_and_types_by_node(name, ns)  # type: ignore[attr-defined]
            subs = node.get_subscriber_names_and_types_by_node(name, ns)  # type: ignore[attr-defined]
            if pubs and subs:
                return {t for t, _ in pubs}, {t for t, _ in subs}
        time.sleep(0.2)
    raise AssertionError(f"node {ns}/{name} did not appear")


@pytest.mark.ros
def test_namespace_node_name_and_remapping_move_the_topics(
    spawn, ros_env, monkeypatch, checkpoint
) -> None:
    for key, value in ros_env.items():
        monkeypatch.setenv(key, value)
    cav = spawn(
        "-m", "gevbev_ros.nodes.cav_node", "--ros-args", "-r", "__ns:=/fleet/v7",
        "-r", "__node:=lidar_bev", "-r", "~/output/evidential_map:=/maps/v7",
        "-r", "~/input/cpm_request:=/v2x/request",
        "-p", "cav_id:=7", "-p", f"checkpoint:={checkpoint}", "-p", "threads:=1",
    )  # fmt: skip
    ego = spawn(
        "-m", "gevbev_ros.nodes.ego_node", "--ros-args", "-r", "__ns:=/fleet/v7",
        "-p", "ego_id:=7", "-p", "cavs:=['8']", "-p", "stage_two:=false",
        "-r", "~/input/cpm_response/cav_8:=/fleet/v8/lidar_bev/output/cpm_response",
    )  # fmt: skip
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("name_probe", context=context)
    try:
        pubs, subs = _graph(node, "lidar_bev", "/fleet/v7")
        assert "/maps/v7" in pubs  # remapped
        assert "/fleet/v7/lidar_bev/output/cpm_response" in pubs  # private, under the namespace
        assert "/fleet/v7/lidar_bev/output/viewer/road_confidence" in pubs
        assert {"/fleet/v7/lidar_bev/input/points", "/v2x/request"} <= subs
        pubs, subs = _graph(node, "ego_node", "/fleet/v7")
        assert {"/fleet/v7/ego_node/output/fused_map", "/fleet/v7/ego_node/output/stats"} <= pubs
        assert "/fleet/v7/ego_node/output/cpm_request" in pubs
        assert {
            "/fleet/v8/lidar_bev/output/cpm_response",
            "/fleet/v7/ego_node/input/hd_map",
        } <= subs
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        for proc in (cav, ego):
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=60)
            assert proc.returncode == 0, out
