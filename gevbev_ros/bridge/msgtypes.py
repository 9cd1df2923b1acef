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


def cpm_qos(reliability: str = "reliable", lifespan_ms: float = 0.0, depth: int = 4) -> QoSProfile:
    """CPM requests and responses: a small KEEP_LAST depth, reliable or best_effort, and for
    the writers a lifespan (ms; 0: unlimited) equal to the deadline, so DDS neither keeps nor
    repairs a sample after it could still be fused (readers take none: a reader-side lifespan
    would drop a late answer before the ego could count it)."""
    from rclpy.duration import Duration

    if reliability not in ("reliable", "best_effort"):
        raise ValueError(f"CPM reliability {reliability!r}: use reliable or best_effort")
    qos = QoSProfile(
        depth=depth,
        history=HistoryPolicy.KEEP_LAST,
        reliability=ReliabilityPolicy.RELIABLE
        if reliability == "reliable"
        else ReliabilityPolicy.BEST_EFFORT,
    )
    if lifespan_ms > 0:
        qos.lifespan = Duration(nanoseconds=int(lifespan_ms * 1e6))
    return qos


def received_ns(info: dict[str, int] | None, fallback_ns: int) -> int:
    """When DDS received a sample (message info's received_timestamp, ns on the system clock),
    not when a callback got to run; fallback_ns where the middleware gives none."""
    value = int((info or {}).get("received_timestamp", 0))
    return value if value > 0 else fallback_ns


def sent_ns(info: dict[str, int] | None) -> int:
    """When the writer published a sample (message info's source_timestamp, ns on the
    writer's system clock: the same clock here, GNSS-disciplined between vehicles); 0 where
    the middleware gives none."""
    return max(int((info or {}).get("source_timestamp", 0)), 0)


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
