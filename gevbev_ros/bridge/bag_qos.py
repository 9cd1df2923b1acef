"""QoS profiles <-> rosbag2's offered_qos_profiles (rosbags `Qos`).

rosbag2 keeps, per topic, the QoS profiles its publishers offered: a YAML list in
metadata.yaml (version 9: policies as lower-case names, `keep_last`, `transient_local`, ...)
and the same list as a YAML string in the MCAP channel's `offered_qos_profiles` metadata.
rosbags writes both from `Qos` tuples and reads them back. Our bags record the profile
gevbev_ros.bridge.msgtypes.default_qos gives each topic (what our publishers offer); bag_play
offers the recorded profile again, as `ros2 bag play` does. Unset durations (0 s: "the
middleware's default") are written as 0 s; the infinite durations other recorders write
(2^63 - 1 ns, and Foxy's per-vendor values) read back as rclpy's Infinite.
"""

from __future__ import annotations

from collections.abc import Sequence

from rclpy.duration import Duration, Infinite
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)

__all__ = ["from_bag_qos", "offered_qos", "replay_qos", "to_bag_qos"]

_INT64_MAX = 2**63 - 1
_FOXY_INFINITE_SEC = 0x7FFFFFFF  # Fast DDS / Connext "infinite" of Foxy bags: sec 2^31 - 1


def _to_time(d: Duration) -> QosTime:
    sec, nsec = divmod(int(d.nanoseconds), 1_000_000_000)
    return QosTime(sec, nsec)


def _from_time(t: QosTime, field: str) -> Duration:
    sec, nsec = int(t.sec), int(t.nsec)
    if sec < 0 or nsec < 0:
        raise ValueError(f"offered_qos_profiles {field}: negative duration {sec} s {nsec} ns")
    total = sec * 1_000_000_000 + nsec
    if total >= _INT64_MAX or sec >= _FOXY_INFINITE_SEC:
        return Infinite
    return Duration(nanoseconds=total)


def to_bag_qos(profile: QoSProfile) -> Qos:
    """The rosbags Qos of an rclpy profile (every policy by name, durations in s + ns)."""
    return Qos(
        QosHistory[profile.history.name],
        int(profile.depth),
        QosReliability[profile.reliability.name],
        QosDurability[profile.durability.name],
        _to_time(profile.deadline),
        _to_time(profile.lifespan),
        QosLiveliness[profile.liveliness.name],
        _to_time(profile.liveliness_lease_duration),
        bool(profile.avoid_ros_namespace_conventions),
    )


def from_bag_qos(qos: Qos) -> QoSProfile:
    """The rclpy profile of a recorded Qos; ValueError naming the policy rclpy lacks (rosbags
    reads unknown names as UNKNOWN)."""
    policies = {
        "history": (HistoryPolicy, qos.history),
        "reliability": (ReliabilityPolicy, qos.reliability),
        "durability": (DurabilityPolicy, qos.durability),
        "liveliness": (LivelinessPolicy, qos.liveliness),
    }
    values = {}
    for field, (enum, value) in policies.items():
        if value.name == "UNKNOWN" or value.name not in enum.__members__:
            raise ValueError(f"offered_qos_profiles {field}: {value.name.lower()} is not a policy")
        values[field] = enum[value.name]
    return QoSProfile(
        **values,
        depth=int(qos.depth),
        deadline=_from_time(qos.deadline, "deadline"),
        lifespan=_from_time(qos.lifespan, "lifespan"),
        liveliness_lease_duration=_from_time(
            qos.liveliness_lease_duration, "liveliness_lease_duration"
        ),
        avoid_ros_namespace_conventions=bool(qos.avoid_ros_namespace_conventions),
    )


def offered_qos(type_name: str, topic: str) -> list[Qos]:
    """What our bags record as the offered profiles of a topic: [default_qos of it]."""
    from gevbev_ros.bridge.msgtypes import default_qos

    return [to_bag_qos(default_qos(type_name, topic))]


def replay_qos(recorded: Sequence[Qos], fallback: QoSProfile) -> QoSProfile | None:
    """The profile to replay a topic with from its recorded offers, as `ros2 bag play` picks
    it: the first offer when all agree on the policies that decide matching (reliability,
    durability, deadline, liveliness and its lease), else None (the caller falls back and says
    so). History and depth are the recorded ones when keep-all or a keep-last depth was
    recorded, else `fallback`'s (DDS discovery does not carry them, so recorders that saw
    remote publishers store `unknown` / 0). ValueError when an offer has a policy rclpy lacks.
    """
    if not recorded:
        return None
    profiles = [from_bag_qos(_with_history(q, fallback)) for q in recorded]

    def matching(p: QoSProfile) -> tuple[object, ...]:
        return (
            p.reliability,
            p.durability,
            p.deadline.nanoseconds,
            p.liveliness,
            p.liveliness_lease_duration.nanoseconds,
        )

    if len({matching(p) for p in profiles}) > 1:
        return None
    return profiles[0]


def _with_history(qos: Qos, fallback: QoSProfile) -> Qos:
    if qos.history == QosHistory.KEEP_ALL or (qos.history == QosHistory.KEEP_LAST and qos.depth):
        return qos
    return qos._replace(history=QosHistory[fallback.history.name], depth=int(fallback.depth))
