"""A vehicle's Fast DDS profile, read back with an XML parser: its datagram size, radio
address and heartbeat period are what was asked for; bad values are refused."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import pytest

from gevbev_ros.link.profile import HEARTBEAT_MS, PACKET_RADIO, VehicleProfile

NS = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}


def _period(root: ET.Element, path: str) -> float:
    node = root.find(path, NS)
    assert node is not None, path
    sec, nanosec = node.find("f:sec", NS), node.find("f:nanosec", NS)
    assert sec is not None and nanosec is not None
    return int(sec.text or "") + int(nanosec.text or "") / 1e9


@pytest.mark.parametrize("heartbeat_ms", [HEARTBEAT_MS, 10, 1500])
def test_profile_says_what_was_asked(tmp_path, heartbeat_ms: int) -> None:
    path = VehicleProfile("10.77.0.3", PACKET_RADIO, heartbeat_ms).write(tmp_path / "p.xml")
    root = ET.parse(path).getroot()
    assert root.findtext("f:transport_descriptors/f:transport_descriptor/f:maxMessageSize",
                         namespaces=NS) == str(PACKET_RADIO)  # fmt: skip
    white = root.findall(".//f:interfaceWhiteList/f:address", NS)
    assert [a.text for a in white] == ["10.77.0.3"]
    assert root.findtext(".//f:useBuiltinTransports", namespaces=NS) == "false"
    writer = "f:data_writer/f:times/f:heartbeatPeriod"
    assert _period(root, writer) == pytest.approx(heartbeat_ms / 1000)
    assert _period(root, "f:data_writer/f:times/f:nackResponseDelay") == 0
    assert _period(root, "f:data_reader/f:times/f:heartbeatResponseDelay") == 0


def test_profile_refuses_bad_values() -> None:
    with pytest.raises(ValueError, match="packet_bytes 100"):
        VehicleProfile("10.77.0.3", 100)
    with pytest.raises(ValueError, match="heartbeat_ms"):
        VehicleProfile("10.77.0.3", PACKET_RADIO, 0)
