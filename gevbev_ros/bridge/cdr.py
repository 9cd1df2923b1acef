"""Walking CDR bytes of a ROS message without decoding it: where each top-level field lies.

The signature of a CPM covers the exact CDR bytes of the message body, i.e. everything
before its last field, the SecurityBlock (docs/security.md). walk() finds that offset in the
serialized bytes (XCDR1 as rmw_fastrtps writes it: primitives aligned to their size from
the start of the payload, strings and sequences as a uint32 length then the elements), so a
receiver reads the sender, the sequence number and the security block straight from the
received bytes and can refuse a message before deserializing it. Malformed bytes (a length
past the end, an odd encapsulation) raise CdrError.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import cache
from typing import Any

__all__ = ["CdrError", "Cursor", "Layout", "Writer", "walk"]

_ENCAP = 4  # encapsulation header: 2-byte representation id, 2-byte options
_SIZES = {
    "boolean": 1, "octet": 1, "char": 1, "uint8": 1, "int8": 1, "int16": 2, "uint16": 2,
    "wchar": 2, "int32": 4, "uint32": 4, "float": 4, "int64": 8, "uint64": 8, "double": 8,
    "long double": 16,
}  # fmt: skip


class CdrError(ValueError):
    """The bytes are not a CDR message of the expected type."""


@dataclass(frozen=True)
class Layout:
    """Where the top-level fields of one serialized message lie: offsets[name] is the
    absolute offset (in `data`) of the field's first byte, end the end of the last field."""

    data: bytes
    little: bool
    offsets: dict[str, int]
    end: int

    def uint32(self, name: str) -> int:
        off = self.offsets[name]
        value: int = struct.unpack_from("<I" if self.little else ">I", self.data, off)[0]
        return value

    def string(self, name: str) -> str:
        """A top-level string field (UTF-8; CdrError if it is not)."""
        off = self.offsets[name]
        n = struct.unpack_from("<I" if self.little else ">I", self.data, off)[0]
        try:
            return self.data[off + 4 : off + 4 + max(n - 1, 0)].decode()
        except UnicodeDecodeError as exc:
            raise CdrError(f"field {name}: not UTF-8") from exc


def walk(data: bytes, msg_class: Any, lengths: list[int] | None = None) -> Layout:
    """The Layout of `data`, the serialized bytes of one `msg_class` message; the offsets of
    every string and sequence length field are appended to `lengths` when given (where a
    fuzzer sets huge lengths)."""
    if len(data) < _ENCAP or data[0] != 0 or data[1] not in (0, 1):
        raise CdrError("not a plain CDR encapsulation (representation 0x0000 / 0x0001)")
    little = data[1] == 1
    offsets: dict[str, int] = {}
    off = _ENCAP
    for name, node in _plan(msg_class):
        off = _align_to(off, node[1])
        offsets[name] = off
        off = _skip(data, off, node, little, lengths)
    return Layout(data, little, offsets, off)


# A plan node: (kind, alignment of its first byte, ...):
#   ("basic", size, size)  ("string", 4, bytes per char)  ("seq", 4, element)
#   ("array", element alignment, element, n)  ("struct", alignment, ((name, node), ...))
Node = tuple[Any, ...]


@cache
def _plan(msg_class: Any) -> tuple[tuple[str, Node], ...]:
    names = list(msg_class.get_fields_and_field_types())
    return tuple((n, _node(t)) for n, t in zip(names, msg_class.SLOT_TYPES, strict=True))


def _node(typ: Any) -> Node:
    import importlib

    kind = type(typ).__name__
    if kind == "BasicType":
        size = _SIZES[typ.typename]
        return ("basic", size, size)
    if kind in ("UnboundedString", "BoundedString"):
        return ("string", 4, 1)
    if kind in ("UnboundedWString", "BoundedWString"):
        return ("string", 4, 4)
    if kind in ("UnboundedSequence", "BoundedSequence"):
        return ("seq", 4, _node(typ.value_type))
    if kind == "Array":
        element = _node(typ.value_type)
        return ("array", element[1], element, typ.size)
    if kind == "NamespacedType":
        cls = getattr(importlib.import_module(".".join(typ.namespaces)), typ.name)
        fields = _plan(cls)
        return ("struct", fields[0][1][1] if fields else 1, fields)
    raise CdrError(f"unsupported field type {typ!r}")


def _align_to(off: int, n: int) -> int:
    return off + (-(off - _ENCAP) % n) if n > 1 else off


def _length(data: bytes, off: int, little: bool, lengths: list[int] | None) -> int:
    if lengths is not None:
        lengths.append(off)
    if off + 4 > len(data):
        raise CdrError(f"length field at byte {off} past the end ({len(data)} bytes)")
    n: int = struct.unpack_from("<I" if little else ">I", data, off)[0]
    return n


def _skip(data: bytes, off: int, node: Node, little: bool, lengths: list[int] | None) -> int:
    """Offset after one value of plan `node` starting at (aligned) `off`."""
    kind = node[0]
    if kind == "basic":
        end = off + node[2]
    elif kind == "string":
        end = off + 4 + node[2] * _length(data, off, little, lengths)
    elif kind in ("seq", "array"):
        if kind == "array":
            element, n, end = node[2], node[3], off
        else:
            element, n, end = node[2], _length(data, off, little, lengths), off + 4
        if element[0] == "basic":
            size = element[2]
            end = (_align_to(end, size) if n else end) + n * size
        else:
            if n > len(data):  # every element takes at least one byte
                raise CdrError(f"sequence of {n} elements at byte {off} past the end")
            for _ in range(n):
                end = _skip(data, _align_to(end, element[1]), element, little, lengths)
    else:
        end = off
        for _, field in node[2]:
            end = _skip(data, _align_to(end, field[1]), field, little, lengths)
    if end > len(data):
        raise CdrError(f"field at byte {off} ends at {end}, past the end ({len(data)} bytes)")
    return end


class Cursor:
    """Reads primitives from CDR bytes at absolute offsets, aligning as the writer did."""

    def __init__(self, data: bytes, off: int, little: bool) -> None:
        self.data, self.off, self.little = data, off, little

    def _take(self, fmt: str, size: int) -> int:
        off = _align_to(self.off, size)
        if off + size > len(self.data):
            raise CdrError(f"{size}-byte field at byte {off} past the end ({len(self.data)})")
        self.off = off + size
        value: int = struct.unpack_from(("<" if self.little else ">") + fmt, self.data, off)[0]
        return value

    def u8(self) -> int:
        return self._take("B", 1)

    def u32(self) -> int:
        return self._take("I", 4)

    def u64(self) -> int:
        return self._take("Q", 8)

    def octets(self) -> bytes:
        """A uint8[] sequence."""
        n = self.u32()
        if self.off + n > len(self.data):
            raise CdrError(f"{n}-byte sequence at byte {self.off} past the end")
        out = self.data[self.off : self.off + n]
        self.off += n
        return out


class Writer:
    """Appends primitives to CDR bytes, aligned as rmw_fastrtps aligns them (zero padding)."""

    def __init__(self, data: bytes, little: bool = True) -> None:
        self.out, self.little = bytearray(data), little

    def _put(self, fmt: str, size: int, value: int) -> None:
        self.out += bytes(_align_to(len(self.out), size) - len(self.out))
        self.out += struct.pack(("<" if self.little else ">") + fmt, value)

    def u8(self, value: int) -> None:
        self._put("B", 1, value)

    def u32(self, value: int) -> None:
        self._put("I", 4, value)

    def u64(self, value: int) -> None:
        self._put("Q", 8, value)

    def octets(self, value: bytes) -> None:
        self.u32(len(value))
        self.out += value
