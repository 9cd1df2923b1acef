"""One source of truth: our .msg files in rosbags hash exactly like the compiled types."""

from __future__ import annotations

import json

import pytest
import rclpy
from rclpy.context import Context

from gevbev_ros.bridge.typestore import msg_definitions, msg_dir, typestore
from tests.gevbev_ros.msg_samples import MSG_TYPES, msg_class


def test_rosbags_registers_every_message() -> None:
    assert sorted(name.rsplit("/", 1)[1] for name in msg_definitions()) == sorted(MSG_TYPES)


@pytest.mark.ros
def test_rosbags_hashes_equal_compiled_type_hashes(ros_env: dict[str, str], monkeypatch) -> None:
    for key, value in ros_env.items():
        monkeypatch.setenv(key, value)
    store = typestore()
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("type_hashes", context=context)
    try:
        for name in MSG_TYPES:
            topic = f"/hash/{name}"
            node.create_publisher(msg_class(name), topic, 1)
            (info,) = node.get_publishers_info_by_topic(topic)
            compiled = str(info.topic_type_hash)
            from_msg_files = store.hash_rihs01(f"gevbev_msgs/msg/{name}")
            assert compiled == from_msg_files, name
            description = json.loads((msg_dir() / f"{name}.json").read_text())
            generated = {h["type_name"]: h["hash_string"] for h in description["type_hashes"]}
            assert generated[f"gevbev_msgs/msg/{name}"] == compiled, name
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
