"""A vehicle's Fast DDS profile, read back with an XML parser: its radio address, and on
the CPM topics the datagram size and heartbeat period asked for; bad values are refused.
That Fast DDS applies them: test_link.py::test_radio_datagrams_only_on_the_cpm_topics."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import pytest

from gevbev_ros.link.profile import HEARTBEAT_MS, PACKET_DEFAULT, PACKET_RADIO, VehicleProfile

NS = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}


def _period(root: ET.Element, path: str) -> float:
    node = root.find(path, NS)
    assert node is not None, path
    sec, nanosec = node.find("f:sec", NS), node.find("f:nanosec", NS)
    assert sec is not None and nanosec is not None
    return int(sec.text or "") + int(nanosec.text or "") / 1e9


@pytest.mark.parametrize("heartbeat_ms", [HEARTBEAT_MS, 10, 1500])
def test_profile_says_what_was_asked(tmp_path, heartbeat_ms: int) -> None:
    topics = ("/cpm/request", "/cav_7/cpm/response")
    profile = VehicleProfile("10.77.0.3", PACKET_RADIO, heartbeat_ms, cpm_topics=topics)
    root = ET.parse(profile.write(tmp_path / "p.xml")).getroot()
    # the vehicle's own traffic keeps 64 KB datagrams; only the CPM topics are cut
    assert root.findtext("f:transport_descriptors/f:transport_descriptor/f:maxMessageSize",
                         namespaces=NS) == str(PACKET_DEFAULT)  # fmt: skip
    white = root.findall(".//f:interfaceWhiteList/f:address", NS)
    assert [a.text for a in white] == ["10.77.0.3"]
    assert root.findtext(".//f:useBuiltinTransports", namespaces=NS) == "false"
    for kind in ("data_writer", "data_reader"):
        named = [e.get("profile_name") for e in root.findall(f"f:{kind}", NS)]
        assert named[1:] == list(topics), named  # the default first, then one per topic
    for topic in topics:
        writer = f"f:data_writer[@profile_name='{topic}']"
        assert _period(root, f"{writer}/f:times/f:heartbeatPeriod") == pytest.approx(
            heartbeat_ms / 1000
        )
        assert _period(root, f"{writer}/f:times/f:nackResponseDelay") == 0
        prop = root.find(f"{writer}/f:propertiesPolicy/f:properties/f:property", NS)
        assert prop is not None
        assert prop.findtext("f:name", namespaces=NS) == "fastdds.max_message_size"
        assert prop.findtext("f:value", namespaces=NS) == str(PACKET_RADIO)
        reader = f"f:data_reader[@profile_name='{topic}']"
        assert _period(root, f"{reader}/f:times/f:heartbeatResponseDelay") == 0
    # the default writer keeps Fast DDS's heartbeat: the vehicle's own topics need no 10 ms
    assert root.find("f:data_writer[@is_default_profile='true']/f:times", NS) is None


def test_profile_refuses_bad_values() -> None:
    with pytest.raises(ValueError, match="packet_bytes 100"):
        VehicleProfile("10.77.0.3", 100)
    with pytest.raises(ValueError, match="heartbeat_ms"):
        VehicleProfile("10.77.0.3", PACKET_RADIO, 0)
