"""Exact wire bytes of a message: serialize once, pad as DDS does, publish those bytes.

Fast DDS carries serialized payloads in 4-byte multiples between processes: a payload of
len(serialize_message(msg)) = 9351 bytes arrives as 9352. `wire_bytes` pads the CDR itself and
records the pad count in the encapsulation options (XCDR: low 2 bits of byte 3), so the bytes a
node measures and publishes are byte-for-byte what a raw subscriber in another process receives.
"""

from __future__ import annotations

from typing import Any

from rclpy.serialization import serialize_message


def pad_cdr(cdr: bytes | bytearray | memoryview) -> bytes:
    """CDR bytes padded to a multiple of 4, pad count set in the encapsulation options."""
    data = bytes(cdr)
    pad = -len(data) % 4
    if pad == 0:
        return data
    if len(data) < 4:
        raise ValueError("CDR data shorter than its 4-byte encapsulation header")
    options = data[3] & 0xFC | pad
    return data[:3] + bytes([options]) + data[4:] + b"\x00" * pad


def wire_bytes(msg: Any) -> bytes:
    """The bytes of `msg` as they cross DDS; publish them with publisher.publish(bytes)."""
    return pad_cdr(serialize_message(msg))
