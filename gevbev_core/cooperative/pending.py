"""The pending table: the ego's open requests, the answers that arrive for them, closing."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Collection
from dataclasses import dataclass, field
from enum import Enum

from gevbev_core.cooperative.planner import EgoView
from gevbev_core.cpm.select import CpmRequestData, CpmResponseData

__all__ = ["Admission", "Arrival", "Closed", "Pending", "PendingTable", "WireSize"]


@dataclass(frozen=True)
class WireSize:
    """Bytes of one received response: total (as received), its road and object cell
    evidence, its stage-two part (proposals + keypoints) and its security block."""

    total: int = 0
    road: int = 0
    object: int = 0
    stage_two: int = 0
    security: int = 0


@dataclass(frozen=True)
class Arrival:
    """One response as it arrived: decoded (or why it could not be), its sender, its arrival
    time (ns, the clock of the request's deadline), its size on the wire and when the sender
    published it (sent_ns: the writer's source timestamp, same clock; 0: unknown)."""

    sender_id: str
    arrival_ns: int
    response: CpmResponseData | None
    wire: WireSize = field(default_factory=WireSize)
    problem: str = ""  # why the response could not be decoded (response is None then)
    sent_ns: int = 0


@dataclass
class Pending:
    """One open request: what the ego asked (mode, request), its own evidence of that frame
    and the answers so far (arrival order). opened_ns: when the request went out."""

    mode: str
    request: CpmRequestData
    ego: EgoView
    opened_ns: int
    arrivals: list[Arrival] = field(default_factory=list)

    def senders(self) -> set[str]:
        return {a.sender_id for a in self.arrivals}


@dataclass(frozen=True)
class Closed:
    """A closed request as the table remembers it: when it closed, its mode, when it was
    opened and its deadline (ns; None: none), so that a late answer can still be learnt from."""

    at_ns: int
    mode: str
    opened_ns: int
    deadline_ns: int | None


class Admission(Enum):
    """What PendingTable.add did with an answer."""

    ADDED = "added"  # kept; the request waits for more
    COMPLETE = "complete"  # kept, and every expected sender has answered: closed now
    LATE = "late"  # its request was already closed (deadline passed)
    UNKNOWN = "unknown"  # no such request of ours (another ego's, or long gone)


class PendingTable:
    """Open requests by sequence number; thread-safe.

    A request closes when every expected sender answered (add -> COMPLETE) or when its
    deadline passed (due). Closed sequence numbers are remembered (the last keep_closed), so
    an answer that comes after its request closed is told apart (LATE) from a stray one.
    """

    def __init__(self, expected: Collection[str] = (), *, keep_closed: int = 1024) -> None:
        self.expected = frozenset(expected)
        self.keep_closed = keep_closed
        self._open: dict[int, Pending] = {}
        self._closed: OrderedDict[int, Closed] = OrderedDict()
        self._lock = threading.Lock()

    def open(self, pending: Pending) -> None:
        with self._lock:
            self._open[pending.request.seq] = pending

    def request(self, seq: int) -> CpmRequestData | None:
        """The open request `seq` (to decode an answer against), or None."""
        with self._lock:
            p = self._open.get(seq)
            return None if p is None else p.request

    def closed(self, seq: int) -> Closed | None:
        """The closed request `seq`, if it was ours and is closed (the last keep_closed)."""
        with self._lock:
            return self._closed.get(seq)

    def add(self, seq: int, arrival: Arrival) -> tuple[Admission, Pending | None]:
        """Record an answer to request `seq`; the pending request when this closed it."""
        with self._lock:
            p = self._open.get(seq)
            if p is None:
                late = seq in self._closed
                return (Admission.LATE if late else Admission.UNKNOWN), None
            p.arrivals.append(arrival)
            if self.expected and self.expected <= p.senders():
                self._close(seq, arrival.arrival_ns)
                return Admission.COMPLETE, p
            return Admission.ADDED, None

    def due(self, now_ns: int) -> list[Pending]:
        """Close and return the requests whose deadline has passed at now_ns (oldest first)."""
        with self._lock:
            seqs = [
                s
                for s, p in self._open.items()
                if p.request.deadline_ns is not None and now_ns >= p.request.deadline_ns
            ]
            return [self._close(s, now_ns) for s in seqs]

    def next_deadline_ns(self) -> int | None:
        """The earliest deadline of the open requests (ns), None: none open has one."""
        with self._lock:
            deadlines = [
                p.request.deadline_ns for p in self._open.values()
                if p.request.deadline_ns is not None
            ]  # fmt: skip
            return min(deadlines, default=None)

    def close_all(self, now_ns: int) -> list[Pending]:
        """Close every open request (shutdown)."""
        with self._lock:
            return [self._close(s, now_ns) for s in list(self._open)]

    def __len__(self) -> int:
        with self._lock:
            return len(self._open)

    def _close(self, seq: int, now_ns: int) -> Pending:
        p = self._open.pop(seq)
        self._closed[seq] = Closed(now_ns, p.mode, p.opened_ns, p.request.deadline_ns)
        while len(self._closed) > self.keep_closed:
            self._closed.popitem(last=False)
        return p
