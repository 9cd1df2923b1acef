"""A node's counters as diagnostic_msgs: headline first, then every counter."""

from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.serialization import deserialize_message, serialize_message

from gevbev_ros.params import Counters


def test_counters_become_one_ok_status_with_every_counter() -> None:
    c = Counters()
    c.add("responses", 3)
    c.add("bad_cloud")
    arr = c.diagnostics("gevbev/cav_node/641", "641", "median 12 ms/frame", median_ms="12.0")
    back = deserialize_message(serialize_message(arr), DiagnosticArray)
    (status,) = back.status
    assert status.level == DiagnosticStatus.OK and status.hardware_id == "641"
    assert status.name == "gevbev/cav_node/641" and status.message == "median 12 ms/frame"
    assert [(v.key, v.value) for v in status.values] == [
        ("median_ms", "12.0"),
        ("bad_cloud", "1"),
        ("responses", "3"),
    ]
