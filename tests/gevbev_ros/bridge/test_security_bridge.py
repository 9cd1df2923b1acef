"""The CDR walk and signed CPMs on the wire, checked against rclpy and rosbags' own readers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message

from gevbev_core.trust import Gate, Reason, SignerKind, init_ca, issue
from gevbev_ros.bridge.arrays import to_seq
from gevbev_ros.bridge.cdr import CdrError, walk
from gevbev_ros.bridge.security import read_signed, sign_to_wire, tail_generation_ns
from gevbev_ros.bridge.typestore import typestore
from tests.gevbev_ros.msg_samples import MSG_TYPES, fields_equal, msg_class, sample


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("keys") / "k"
    init_ca(d)
    for vid in ("641", "650"):
        issue(d, vid)
    return d


@pytest.mark.parametrize("name", MSG_TYPES)
def test_walk_ends_where_the_serialized_message_ends(name: str) -> None:
    msg = sample(name)
    data = serialize_message(msg)
    layout = walk(data, msg_class(name))
    assert layout.end == len(data)
    assert list(layout.offsets) == list(msg.get_fields_and_field_types())
    for cut in (len(data) - 1, len(data) // 2, 5):
        with pytest.raises(CdrError):
            walk(data[:cut], msg_class(name))


def test_walk_over_every_alignment() -> None:
    """Strings and sequences of every length shift the fields after them through every
    alignment; the walk must still end exactly at the end."""
    cls = msg_class("CpmResponse")
    for n in range(9):
        msg = sample("CpmResponse")
        msg.sender_id = "x" * n
        msg.proposal_scores = to_seq(np.zeros(n), np.float32)
        msg.keypoint_packed = to_seq(np.arange(n), np.uint8)
        msg.security.certificate = to_seq(np.arange(n), np.uint8)
        data = serialize_message(msg)
        layout = walk(data, cls)
        assert layout.end == len(data)
        assert layout.string("sender_id") == "x" * n and layout.uint32("request_seq") == 42


def test_signed_response_reads_back_like_rosbags_reads_it(store: Path) -> None:
    gate = Gate.open("enforce", store, "650")
    msg = sample("CpmResponse")
    wire = sign_to_wire(msg, gate)
    head = read_signed(wire, msg_class("CpmResponse"))
    assert head.sender_id == "650" and head.key == ("641", 42)
    assert head.security.signer is SignerKind.CERTIFICATE
    # the body is every byte before the security block, and the message reads back whole
    assert wire[4:].startswith(head.body) and len(head.body) > 100_000
    back = deserialize_message(wire, msg_class("CpmResponse"))
    back.security = msg.security = type(msg.security)()
    assert fields_equal(back, msg)
    # an independent reader (rosbags) sees the same security block
    ref = typestore().deserialize_cdr(wire, "gevbev_msgs/msg/CpmResponse").security
    assert bytes(ref.signature) == head.security.signature
    assert bytes(ref.certificate) == head.security.certificate
    assert int(ref.generation_time) == head.security.generation_ns
    back = deserialize_message(wire, msg_class("CpmResponse"))
    assert back.sender_id == "650" and len(back.security.signature) == 64
    assert 8 + 64 + 119 < head.security_bytes < 8 + 64 + 119 + 32


def test_signature_verifies_and_tampering_is_caught(store: Path) -> None:
    sender, ego = Gate.open("enforce", store, "650"), Gate.open("enforce", store, "641")
    cls = msg_class("CpmResponse")
    wire = sign_to_wire(sample("CpmResponse"), sender)
    head = read_signed(wire, cls)
    assert ego.admit(head.sender_id, head.key, head.body, head.security) is None
    assert ego.admit(head.sender_id, head.key, head.body, head.security) is Reason.REPLAY
    msg = sample("CpmResponse")
    msg.request_seq = 43
    wire = bytearray(sign_to_wire(msg, sender))
    road = walk(bytes(wire), cls).offsets["road"]
    wire[road + 20] ^= 0x10  # one bit of the evidence
    head = read_signed(bytes(wire), cls)
    assert ego.admit(head.sender_id, head.key, head.body, head.security) is Reason.BAD_SIGNATURE
    spoof = sample("CpmResponse")
    spoof.request_seq = 44
    spoof.sender_id = "641"  # signed with 650's key, claiming another vehicle
    head = read_signed(sign_to_wire(spoof, sender), cls)
    assert ego.admit(head.sender_id, head.key, head.body, head.security) is (
        Reason.SENDER_MISMATCH
    )
    assert ego.rejected.as_dict() == {"bad_signature": 1, "replay": 1, "sender_mismatch": 1}


def test_unsigned_when_off_and_requests_sign_too(store: Path) -> None:
    off = Gate.open("off", "", "641")
    wire = sign_to_wire(sample("CpmRequest"), off)
    head = read_signed(wire, msg_class("CpmRequest"))
    assert head.security.signer is SignerKind.NONE and head.key == (42,)
    assert head.security_bytes <= 28  # an empty block
    ego = Gate.open("enforce", store, "641")
    head = read_signed(sign_to_wire(sample("CpmRequest"), ego), msg_class("CpmRequest"))
    cav = Gate.open("enforce", store, "650")
    assert cav.admit(head.sender_id, head.key, head.body, head.security) is None


def test_generation_time_read_from_the_end(store: Path) -> None:
    """The precheck reads the generation time of a signed message from its last 76 bytes:
    equal to the parsed block's at every length (every padding), None when unsigned."""
    gate = Gate.open("enforce", store, "650")
    for n in range(9):
        msg = sample("CpmResponse")
        msg.sender_id = "6" * (n + 1)
        msg.keypoint_packed = to_seq(np.arange(n), np.uint8)
        wire = sign_to_wire(msg, gate)
        assert (
            tail_generation_ns(wire)
            == read_signed(wire, msg_class("CpmResponse")).security.generation_ns
        )
    off = Gate.open("off", "", "650")
    assert tail_generation_ns(sign_to_wire(sample("CpmResponse"), off)) is None
    assert tail_generation_ns(b"\x00\x01\x00\x00" + bytes(100)) is None
