"""Message classes and QoS chosen by type name ('sensor_msgs/msg/PointCloud2')."""

from __future__ import annotations

import importlib
from typing import Any

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)

#: Types replayed best-effort like a sensor driver publishes them.
SENSOR_TYPES = frozenset({"sensor_msgs/msg/PointCloud2", "sensor_msgs/msg/Image"})
#: Types published once per bag or rarely: latched so late subscribers still get them.
LATCHED_TYPES = frozenset({"nav_msgs/msg/OccupancyGrid"})


def message_class(type_name: str) -> Any:
    """The rclpy class for 'pkg/msg/Name'; ImportError/AttributeError if not installed."""
    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def default_qos(type_name: str, topic: str) -> QoSProfile:
    """Sensor data QoS for clouds, latched for maps, reliable keep-last-10 otherwise."""
    if type_name in SENSOR_TYPES:
        return qos_profile_sensor_data
    if type_name in LATCHED_TYPES or topic == "/tf_static":
        return QoSProfile(
            depth=1,
            history=HistoryPolicy.KEEP_LAST,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )
    depth = 100 if topic == "/tf" else 10
    return QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)


def qos_from_name(name: str) -> QoSProfile:
    """'sensor' | 'reliable' | 'latched' -> profile (for --qos TOPIC=NAME overrides)."""
    profiles = {
        "sensor": qos_profile_sensor_data,
        "reliable": QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE),
        "latched": QoSProfile(
            depth=1,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL,
        ),
    }
    if name not in profiles:
        raise ValueError(f"unknown QoS '{name}': use one of {', '.join(profiles)}")
    return profiles[name]
