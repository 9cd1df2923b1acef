"""The RViz and Foxglove configs in config/ parse and show topics the demo graph has: the
ego's viewer twins and fused boxes, the sample bag's ego LiDAR and ground truth."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import yaml

from gevbev_ros.demo import SAMPLE_BAG, bag_cavs, bag_topics
from gevbev_ros.topics import cav_remaps, ego_remaps, monitor_remaps

CONFIG = Path(__file__).resolve().parents[2] / "config"


def _graph() -> tuple[str, set[str]]:
    """(the sample bag's ego id, every topic of the demo on it)."""
    bag = set(bag_topics(SAMPLE_BAG))
    cavs = bag_cavs(SAMPLE_BAG)
    ego, modes = cavs[0], ["cpm_all", "cpm_road", "share_all"]
    topics = bag | set(ego_remaps(ego, cavs[1:], modes).values())
    topics |= set(monitor_remaps(ego, modes).values())
    for cav in cavs:
        topics |= set(cav_remaps(cav).values())
    return ego, topics


def _rviz_displays(node: Any) -> list[dict[str, Any]]:
    """Every block of the RViz config with a Topic block (its displays), depth first."""
    out = []
    if isinstance(node, dict):
        if isinstance(node.get("Topic"), dict):
            out.append(node)
        for value in node.values():
            out += _rviz_displays(value)
    elif isinstance(node, list):
        for value in node:
            out += _rviz_displays(value)
    return out


def _rviz_topics(node: Any) -> list[tuple[str, str]]:
    """(display class, topic) of every display with a topic."""
    return [(d["Class"], d["Topic"]["Value"]) for d in _rviz_displays(node) if "Class" in d]


def test_rviz_config_shows_the_fused_output() -> None:
    ego, topics = _graph()
    rviz = yaml.safe_load((CONFIG / "gevbev.rviz").read_text())
    assert rviz["Visualization Manager"]["Global Options"]["Fixed Frame"] == "map"
    shown = _rviz_topics(rviz)
    assert {t for _, t in shown} <= topics, {t for _, t in shown} - topics
    maps = {t for c, t in shown if c == "rviz_default_plugins/Map"}
    assert maps == {"/ego/viewer/road_confidence", "/ego/viewer/road_uncertainty"}
    assert ("rviz_default_plugins/MarkerArray", "/ego/viewer/boxes") in shown
    assert ("rviz_default_plugins/PointCloud2", f"/cav_{ego}/lidar/points") in shown


def test_foxglove_layout_shows_the_fused_output() -> None:
    _, topics = _graph()
    layout = json.loads((CONFIG / "foxglove_layout.json").read_text())
    panels = layout["configById"]
    scene = next(v for k, v in panels.items() if k.startswith("3D!"))
    assert set(scene["topics"]) <= topics
    assert {"/ego/viewer/road_confidence", "/ego/viewer/boxes"} <= set(scene["topics"])
    plotted = {p["value"].split(".")[0] for k, v in panels.items() if k.startswith("Plot!")
               for p in v["paths"]}  # fmt: skip
    assert plotted <= topics


def test_rviz_requests_what_the_bag_offers() -> None:
    # a request the recorded offer cannot meet (reliable from best effort, transient local from
    # volatile) matches no publisher: the display stays empty without an error
    from rosbags.rosbag2 import Reader

    with Reader(SAMPLE_BAG) as reader:
        offered = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
    rviz = yaml.safe_load((CONFIG / "gevbev.rviz").read_text())
    checked = 0
    for display in _rviz_displays(rviz):
        topic, block = display["Topic"]["Value"], display["Topic"]
        if topic not in offered:
            continue  # a node's output, not the bag's
        (qos,) = offered[topic]
        if block["Reliability Policy"] == "Reliable":
            assert qos.reliability.name == "RELIABLE", topic
        if block["Durability Policy"] == "Transient Local":
            assert qos.durability.name == "TRANSIENT_LOCAL", topic
        checked += 1
    assert checked >= 2  # the ego's LiDAR and the ground-truth markers
