"""Fast DDS profiles of the vehicles on the radio link (FASTRTPS_DEFAULT_PROFILES_FILE).

A vehicle's participants use UDPv4 only, on the vehicle's radio address: no shared memory,
so DDS data between vehicles crosses the link, and traffic between the vehicle's own
processes goes to its own address, i.e. over its loopback, unshaped. Discovery is multicast on
the radio (ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET inside the namespace).

Only the CPM topics cross the link, and they alone get the radio's settings, by a profile
named after the topic (rmw_fastrtps loads a writer's or reader's profile by its topic name):
packet_bytes is their writers' largest datagram (the writer property fastdds.max_message_size).
The DDS default, 65,500, sends a large sample as 64 KB datagrams that IP cuts into ~44
packets, and losing any one of them loses the datagram; the radio profile (PACKET_RADIO,
1,400 bytes: the GeoNetworking payload of a V2X radio) makes RTPS fragment samples itself,
so a lost packet costs a packet. The vehicle's own traffic (clouds, maps) keeps 64 KB
datagrams on its loopback: cut into 1,400-byte fragments, a 1 MB cloud costs each of its
readers some 750 datagrams of CPU, which the answers on two cores pay for (docs/link.md).
Reliable CPM writers send heartbeats every heartbeat_ms (Fast DDS: 3 s; here 10 ms), so a
lost fragment is repaired within the deadline rather than seconds later: the receiver hears of
it at the next heartbeat and asks for it again at once. At 6 Mbit/s with 5 % loss and a 100 ms
deadline, 50 ms met 31-32 of 40 requests on a validate drive, 10 ms 36-39 (docs/RESULTS.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

__all__ = ["HEARTBEAT_MS", "PACKET_DEFAULT", "PACKET_RADIO", "VehicleProfile"]

PACKET_DEFAULT = 65500
PACKET_RADIO = 1400
SOCKET_BUFFER = 4 * 1024 * 1024  # net.core.rmem_max on this machine kind
HEARTBEAT_MS = 10  # reliable writers' heartbeat period (chosen on LONG40, docs/RESULTS.md)


@dataclass(frozen=True)
class VehicleProfile:
    """The DDS transport of one vehicle: its radio address; the CPM topics' datagram size and
    heartbeat."""

    address: str
    packet_bytes: int = PACKET_DEFAULT
    heartbeat_ms: int = HEARTBEAT_MS
    cpm_topics: tuple[str, ...] = ()  # the topics that cross the link (full ROS names)

    def __post_init__(self) -> None:
        if not 512 <= self.packet_bytes <= PACKET_DEFAULT:
            raise ValueError(f"packet_bytes {self.packet_bytes}: expected 512 .. {PACKET_DEFAULT}")
        if self.heartbeat_ms < 1:
            raise ValueError("heartbeat_ms must be >= 1")

    def xml(self) -> str:
        sec, ms = divmod(self.heartbeat_ms, 1000)
        heartbeat = f"<sec>{sec}</sec><nanosec>{ms * 1_000_000}</nanosec>"
        cpm = "".join(
            f"""
  <data_writer profile_name="{topic}">
    <qos><data_sharing><kind>OFF</kind></data_sharing></qos>
    <times>
      <heartbeatPeriod>{heartbeat}</heartbeatPeriod>
      <nackResponseDelay><sec>0</sec><nanosec>0</nanosec></nackResponseDelay>
    </times>
    <propertiesPolicy>
      <properties>
        <property>
          <name>fastdds.max_message_size</name>
          <value>{self.packet_bytes}</value>
        </property>
      </properties>
    </propertiesPolicy>
  </data_writer>
  <data_reader profile_name="{topic}">
    <qos><data_sharing><kind>OFF</kind></data_sharing></qos>
    <times>
      <heartbeatResponseDelay><sec>0</sec><nanosec>0</nanosec></heartbeatResponseDelay>
    </times>
  </data_reader>"""
            for topic in self.cpm_topics
        )
        return f"""<?xml version="1.0" encoding="UTF-8" ?>
<!-- gevbev radio-link vehicle profile (gevbev_ros/link/profile.py), address {self.address} -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>gevbev_radio</transport_id>
      <type>UDPv4</type>
      <maxMessageSize>{PACKET_DEFAULT}</maxMessageSize>
      <sendBufferSize>{SOCKET_BUFFER}</sendBufferSize>
      <receiveBufferSize>{SOCKET_BUFFER}</receiveBufferSize>
      <interfaceWhiteList>
        <address>{self.address}</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="gevbev_vehicle" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>gevbev_radio</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
  <data_writer profile_name="gevbev_vehicle_writer" is_default_profile="true">
    <qos>
      <data_sharing><kind>OFF</kind></data_sharing>
    </qos>
  </data_writer>
  <data_reader profile_name="gevbev_vehicle_reader" is_default_profile="true">
    <qos>
      <data_sharing><kind>OFF</kind></data_sharing>
    </qos>
  </data_reader>{cpm}
</profiles>
"""

    def write(self, path: Path) -> Path:
        path.write_text(self.xml())
        return path
