"""QoS profiles <-> rosbag2 offered_qos_profiles: round trips, what `ros2 bag record` writes,
how a replay profile is chosen."""

from __future__ import annotations

import pytest
from rclpy.duration import Duration, Infinite
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from rosbags.rosbag2.metadata import dump_qos_v9, parse_qos

from gevbev_ros.bridge.bag_qos import from_bag_qos, offered_qos, replay_qos, to_bag_qos
from gevbev_ros.bridge.msgtypes import default_qos

LATCHED = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)


@pytest.mark.parametrize(
    "profile",
    [
        qos_profile_sensor_data,
        LATCHED,
        QoSProfile(
            history=HistoryPolicy.KEEP_ALL,
            depth=0,
            reliability=ReliabilityPolicy.BEST_EFFORT,
            deadline=Duration(seconds=1, nanoseconds=5),
            lifespan=Duration(nanoseconds=300),
            liveliness=LivelinessPolicy.MANUAL_BY_TOPIC,
            liveliness_lease_duration=Duration(seconds=2),
            avoid_ros_namespace_conventions=True,
        ),
    ],
)
def test_profiles_survive_the_metadata_yaml(profile: QoSProfile) -> None:
    # through rosbags' own v9 dump / parse: what metadata.yaml and the MCAP channel hold
    (back,) = parse_qos(dump_qos_v9([to_bag_qos(profile)]))
    assert from_bag_qos(back) == profile


def test_a_ros2_bag_record_profile_reads_back() -> None:
    # as Jazzy's `ros2 bag record` writes a remote publisher's offer: history unknown, depth
    # 0, infinite durations (2^63 - 1 ns)
    infinite = {"sec": 9223372036, "nsec": 854775807}
    recorded = parse_qos(
        [
            {
                "history": "unknown",
                "depth": 0,
                "reliability": "reliable",
                "durability": "transient_local",
                "deadline": infinite,
                "lifespan": infinite,
                "liveliness": "automatic",
                "liveliness_lease_duration": infinite,
                "avoid_ros_namespace_conventions": False,
            }
        ]
    )
    with pytest.raises(ValueError, match="history: unknown"):
        from_bag_qos(recorded[0])
    fallback = default_qos("tf2_msgs/msg/TFMessage", "/tf_static")
    chosen = replay_qos(recorded, fallback)
    assert chosen is not None
    assert chosen.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert chosen.reliability == ReliabilityPolicy.RELIABLE
    assert chosen.deadline == Infinite and chosen.liveliness == LivelinessPolicy.AUTOMATIC
    assert (chosen.history, chosen.depth) == (fallback.history, fallback.depth)  # depth 0


def test_replay_takes_the_recorded_offer_unless_the_offers_disagree() -> None:
    fallback = default_qos("gevbev_msgs/msg/BoxArray", "/gt/objects")
    assert replay_qos([], fallback) is None
    assert replay_qos([to_bag_qos(LATCHED)] * 2, fallback) == LATCHED
    mixed = [to_bag_qos(LATCHED), to_bag_qos(qos_profile_sensor_data)]
    assert replay_qos(mixed, fallback) is None


def test_offered_qos_is_default_qos() -> None:
    for msgtype, topic in [
        ("sensor_msgs/msg/PointCloud2", "/cav_1/lidar/points"),
        ("tf2_msgs/msg/TFMessage", "/tf_static"),
        ("tf2_msgs/msg/TFMessage", "/tf"),
        ("nav_msgs/msg/OccupancyGrid", "/gt/road"),
    ]:
        (qos,) = offered_qos(msgtype, topic)
        assert from_bag_qos(qos) == default_qos(msgtype, topic)
