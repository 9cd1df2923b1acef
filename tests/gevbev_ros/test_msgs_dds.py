"""Every gevbev_msgs type crosses real DDS between two OS processes, byte-exact."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.gevbev_ros.msg_samples import MSG_TYPES

PEER = str(Path(__file__).with_name("dds_peer.py"))


@pytest.mark.ros
def test_every_message_type_crosses_dds_byte_exact(spawn, tmp_path: Path) -> None:
    sub = spawn(PEER, "sub", str(tmp_path / "sub.json"), "40")
    pub = spawn(PEER, "pub", str(tmp_path / "pub.json"), "45")
    sub_out, _ = sub.communicate(timeout=60)
    pub_out, _ = pub.communicate(timeout=60)
    assert sub.returncode == 0, sub_out
    assert pub.returncode == 0, pub_out
    sent = json.loads((tmp_path / "pub.json").read_text())
    got = json.loads((tmp_path / "sub.json").read_text())
    for name in MSG_TYPES:
        for kind in ("bytes", "obj"):
            assert got[f"{kind}/{name}"]["equal"], f"{kind}/{name}: fields differ from the sample"
        published = bytes.fromhex(sent[name]["wire"])
        serialized = sent[name]["serialized"]
        # Published as wire_bytes (what our nodes do): received byte for byte.
        assert bytes.fromhex(got[f"bytes/{name}"]["wire"]) == published, name
        # Published as an object, Fast DDS pads the CDR payload to a multiple of 4 the same way.
        assert len(bytes.fromhex(got[f"obj/{name}"]["wire"])) == len(published), name
        assert len(published) == serialized + (-serialized) % 4, name
    assert (
        sent["EvidentialMap"]["serialized"] > 1_000_000
    )  # a large message goes through the SHM profile
