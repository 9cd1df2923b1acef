"""Why a message was refused, and the counts by reason."""

from __future__ import annotations

import threading
from enum import StrEnum

__all__ = ["Reason", "Tally"]


class Reason(StrEnum):
    # cheap checks, before any signature is verified
    OVERSIZE = "oversize"  # more bytes than the largest honest message of its type
    UNDECODABLE = "undecodable"  # not a CDR message of its type
    UNSIGNED = "unsigned"
    STALE = "stale"  # generation time outside the accepted window
    REPLAY = "replay"  # a message key (seq) seen from that sender already
    OVER_BUDGET = "over_budget"  # more signatures to check than the node's budget per second
    # the signature
    BAD_CERTIFICATE = "bad_certificate"  # malformed, or not a vehicle certificate
    UNKNOWN_CERTIFICATE = "unknown_certificate"  # not issued by our CA, or digest not known
    EXPIRED_CERTIFICATE = "expired_certificate"
    SENDER_MISMATCH = "sender_mismatch"  # the certificate is another vehicle's
    BAD_SIGNATURE = "bad_signature"
    RATE_LIMITED = "rate_limited"  # valid, but the sender sends faster than its rate limit
    # plausibility of a response's content
    OUT_OF_RANGE = "out_of_range"  # sender farther than the communication range
    OUTSIDE_OBSERVABLE_AREA = "outside_observable_area"  # evidence beyond the sender's sensor
    ABSURD_BOXES = "absurd_boxes"
    ABSURD_KEYPOINTS = "absurd_keypoints"
    ABSURD_EVIDENCE = "absurd_evidence"


class Tally:
    """Thread-safe counts by reason."""

    def __init__(self) -> None:
        self._counts: dict[str, int] = {}
        self._lock = threading.Lock()

    def add(self, reason: Reason, n: int = 1) -> None:
        with self._lock:
            self._counts[reason.value] = self._counts.get(reason.value, 0) + n

    def as_dict(self) -> dict[str, int]:
        with self._lock:
            return dict(sorted(self._counts.items()))

    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())
