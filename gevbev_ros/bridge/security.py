"""Signed CPMs on the wire: the SecurityBlock <-> SecurityData, signing a message's exact CDR
body, and reading a received one's sender, key and security block without deserializing it."""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from gevbev_msgs.msg import SecurityBlock

from gevbev_core.trust import Gate, Reason, SecurityData, SignerKind
from gevbev_ros.bridge.cdr import CdrError, Cursor, Writer, walk
from gevbev_ros.bridge.wire import pad_cdr, wire_bytes

__all__ = [
    "MAX_BYTES",
    "REQUEST_DEPTH",
    "RESPONSE_DEPTH",
    "Draining",
    "SignedHead",
    "block_bound",
    "read_signed",
    "receive",
    "sign_to_wire",
    "tail_generation_ns",
]

SECURITY_FIELD = "security"
_ENCAP_BYTES = 4
#: Per message type: the field naming the sender and the fields that make its replay key.
_IDENTITY = {
    "CpmRequest": ("ego_id", ("seq",)),
    "CpmResponse": ("sender_id", ("ego_id", "request_seq")),
}
#: The largest message a checking node reads, by type (bytes): a request's two masks of a
#: 1000 x 1000 grid packed (2 x 125 kB) with room to spare; a response with float32
#: evidence for every cell of a 500 x 500 grid in both layers (6 MB) and a full stage-two
#: share. Anything larger is refused unread as oversize.
MAX_BYTES = {"CpmRequest": 1 << 20, "CpmResponse": 16 << 20}
#: Subscription depths (keep last) for CPMs: deep enough to hold a 1 kHz flood through a
#: ~0.1 s stall of the executor (a real request then still waits in the queue), bounded so a
#: flood overwrites its own backlog instead of growing it: at most REQUEST_DEPTH x 1 MiB of
#: requests at a cav_node, RESPONSE_DEPTH x 16 MiB of responses per CAV at the ego.
REQUEST_DEPTH, RESPONSE_DEPTH = 100, 20


def _body(data: bytes, msg_class: Any) -> tuple[bytes, Any]:
    layout = walk(data, msg_class)
    if list(layout.offsets)[-1] != SECURITY_FIELD:
        raise CdrError(f"{msg_class.__name__}: its last field is not {SECURITY_FIELD}")
    return data[4 : layout.offsets[SECURITY_FIELD]], layout


def sign_to_wire(msg: Any, gate: Gate) -> bytes:
    """The wire bytes of `msg` (a CpmRequest / CpmResponse, its security block ignored) with
    the security block of `gate` (empty when security is off) over the exact bytes sent
    before it. Serialized once: the serializer leaves its padding bytes unset, so a second
    serialization of the same message need not repeat the signed bytes."""
    from rclpy.serialization import serialize_message

    msg.security = SecurityBlock()
    if gate.signer is None:
        return wire_bytes(msg)
    data = serialize_message(msg)
    body, layout = _body(data, type(msg))
    sec = gate.sign(body)
    out = Writer(data[: layout.offsets[SECURITY_FIELD]], layout.little)
    out.u8(int(sec.signer))
    out.octets(sec.certificate)
    out.octets(sec.digest)
    out.u64(sec.generation_ns)
    out.octets(sec.signature)
    return pad_cdr(bytes(out.out))


def block_bound(gate: Gate) -> int:
    """At most the bytes sign_to_wire adds for `gate`'s security block (0 when it does not
    sign): the full-certificate form, alignment padding included."""
    if gate.signer is None:
        return 0
    certificate = len(gate.signer.identity.certificate.encode())
    # signer u8, then uint8[] certificate / digest (u32 length each), u64 time, signature
    return 1 + 3 + 4 + certificate + 3 + 4 + 8 + 7 + 8 + 4 + 64 + 7


def tail_generation_ns(data: bytes) -> int | None:
    """The generation time of a CPM whose last field, the signature, holds 64 bytes, read
    from its end without parsing the rest (the u64 generation time, then the signature's
    length 64 and its bytes close every signed message); None when the bytes do not end
    that way (unsigned, or not a CPM at all)."""
    if len(data) < _ENCAP_BYTES + 76 or data[0] != 0 or data[1] not in (0, 1):
        return None
    end = len(data) - (data[3] & 3)  # pad_cdr's count in the encapsulation options
    if (end - 76 - _ENCAP_BYTES) % 8:
        return None
    order = "<" if data[1] == 1 else ">"
    if struct.unpack_from(order + "I", data, end - 68)[0] != 64:
        return None
    generation: int = struct.unpack_from(order + "Q", data, end - 76)[0]
    return generation


@dataclass(frozen=True)
class SignedHead:
    """What a receiver checks before deserializing: the claimed sender, the replay key, the
    signed body bytes and the security block; security_bytes: the block's size on the wire."""

    sender_id: str
    key: tuple[object, ...]
    body: bytes
    security: SecurityData
    security_bytes: int


def read_signed(data: bytes, msg_class: Any) -> SignedHead:
    """The SignedHead of received bytes of `msg_class`; CdrError if they are malformed."""
    sender_field, key_fields = _IDENTITY[msg_class.__name__]
    body, layout = _body(data, msg_class)
    cur = Cursor(data, layout.offsets[SECURITY_FIELD], layout.little)
    signer = cur.u8()
    if signer not in (k.value for k in SignerKind):
        raise CdrError(f"SecurityBlock.signer {signer} is unknown")
    cert, digest, gen, sig = cur.octets(), cur.octets(), cur.u64(), cur.octets()
    key = tuple(layout.string(f) if f.endswith("_id") else layout.uint32(f) for f in key_fields)
    return SignedHead(
        layout.string(sender_field),
        key,
        body,
        SecurityData(SignerKind(signer), cert, digest, gen, sig),
        layout.end - layout.offsets[SECURITY_FIELD],
    )


Skip = Callable[[str, tuple[object, ...]], bool]


class Draining:
    """A raw subscription whose callback, once woken, also takes every message already
    queued (up to the queue's depth): one wake-up of the executor, and one turn of the GIL
    (a node's inference thread holds it in 5 ms slices), serve a whole backlog, so a flood
    is refused as fast as it arrives instead of overwriting real messages in the queue.
    callback(raw, info): info is the message info (received_timestamp: when DDS got it).
    drain() takes the queue now, from the executor thread: what DDS received before a
    deadline is served before the deadline's timer closes anything."""

    def __init__(
        self, node: Any, msg_class: Any, topic: str, callback: Callable[[bytes, Any], None],
        qos: Any,
    ) -> None:  # fmt: skip
        self.msg_class, self.callback, self.depth = msg_class, callback, qos.depth
        self.sub = node.create_subscription(msg_class, topic, self._woken, qos, raw=True)

    def _woken(self, raw: bytes, info: Any) -> None:
        self.callback(raw, info)
        self.drain()

    def drain(self) -> None:
        from rclpy.exceptions import InvalidHandle

        for _ in range(self.depth):
            try:
                with self.sub.handle:
                    taken = self.sub.handle.take_message(self.msg_class, True)
            except InvalidHandle:  # destroyed while shutting down
                return
            if taken is None:
                return
            self.callback(taken[0], taken[1])


def receive(
    raw: bytes, msg_class: Any, gate: Gate, counters: Any, *, skip: Skip | None = None,
    log: Any = None,
) -> Any | None:  # fmt: skip
    """The deserialized message of received bytes, or None: not for us (skip(sender, key)
    true), refused by `gate` (enforce: counted in counters as rejected_<reason>), or
    undecodable (counted as undecodable_<type>). The cheap checks come first: size, then
    (enforce) a signature and a fresh generation time at the message's end, then the layout,
    sender and replay key; the signature before deserializing."""
    from rclpy.serialization import deserialize_message

    name = msg_class.__name__
    sender_field, key_fields = _IDENTITY[name]

    def count(reason: Reason, why: str) -> None:
        key = f"rejected_{reason.value}"
        counters.add(key)
        n = counters[key]
        if log is not None and n & (n - 1) == 0:  # the 1st, 2nd, 4th, ... (floods)
            log.warning(f"{name} refused ({reason.value}, {n} so far): {why}")

    def refuse(reason: Reason, why: str) -> bool:
        if not gate.refuse(reason):
            return False
        count(reason, why)
        return True

    if gate.checking:
        if len(raw) > MAX_BYTES[name] and refuse(Reason.OVERSIZE, f"{len(raw)} bytes"):
            return None
        if (reason := gate.precheck(tail_generation_ns(raw))) is not None:
            count(reason, f"{len(raw)} bytes")
            return None
        try:
            head: SignedHead | None = read_signed(raw, msg_class)
        except CdrError as exc:
            if refuse(Reason.UNDECODABLE, str(exc)):
                return None
            head = None
        if head is not None:
            if skip is not None and skip(head.sender_id, head.key):
                return None
            reason = gate.admit(head.sender_id, head.key, head.body, head.security)
            if reason is not None:
                count(reason, f"from {head.sender_id!r}, key {head.key}")
                return None
    try:
        msg = deserialize_message(raw, msg_class)
    except Exception as exc:
        counters.add(f"undecodable_{name.removeprefix('Cpm').lower()}s")
        if log is not None:
            log.error(f"undecodable {name} ({len(raw)} bytes): {exc}")
        return None
    if skip is not None and not gate.checking:
        key = tuple(getattr(msg, f) for f in key_fields)
        if skip(getattr(msg, sender_field), key):
            return None
    return msg
