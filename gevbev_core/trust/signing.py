"""Signing and verifying CPMs: the security block, the signer, the verifier and its checks.

What is signed (ECDSA P-256 / SHA-256, 64-byte r || s):

    "gevbev-cpm-v1\\0" | u16 len(sender id) | sender id (UTF-8) | u64 generation time (ns) |
    HashedId8 of the signer's certificate | body

with big-endian integers; body = the exact CDR bytes of the message before its security block
(gevbev_ros.bridge.cdr). The block carries the signer's full certificate at most once per
certificate_period_s and its HashedId8 otherwise (as IEEE 1609.2 does); a verifier learns the
certificates it checked against the CA and recognises their digests afterwards.

The verifier's order puts the cheap refusals first, so a flood costs no ECDSA verify: unsigned,
stale (generation time outside the window), replay (sender and message key already accepted),
the node's budget of verifications per second; then the certificate (known or CA-issued, valid
now, a vehicle's, of the claimed sender), the signature, and last the sender's rate limit.
"""

from __future__ import annotations

import struct
import time
from collections import OrderedDict
from collections.abc import Hashable
from dataclasses import dataclass
from enum import IntEnum, StrEnum

from gevbev_core.trust.certificate import DIGEST_BYTES, Certificate, CertKind
from gevbev_core.trust.ecdsa import sign, verify
from gevbev_core.trust.errors import TrustError
from gevbev_core.trust.keystore import Identity
from gevbev_core.trust.limits import RateLimiter, ReplayWindow
from gevbev_core.trust.reasons import Reason

__all__ = [
    "SecurityData",
    "SecurityMode",
    "Signer",
    "SignerKind",
    "TrustPolicy",
    "Verifier",
    "signed_payload",
]

_DOMAIN = b"gevbev-cpm-v1\0"


class SecurityMode(StrEnum):
    """off: neither sign nor check; sign: sign, check and count, accept all (a mixed fleet
    migrating); enforce: sign, and refuse what fails a check."""

    OFF = "off"
    SIGN = "sign"
    ENFORCE = "enforce"

    @staticmethod
    def parse(value: str, where: str) -> SecurityMode:
        """The mode named `value`; "False" too means off (YAML 1.1 reads `-p security:=off`
        as the boolean false)."""
        try:
            return SecurityMode("off" if value == "False" else value)
        except ValueError:
            raise TrustError(
                f"{where}: security {value!r} unknown: use off, sign or enforce"
            ) from None


class SignerKind(IntEnum):
    NONE = 0
    DIGEST = 1  # the certificate's HashedId8 only
    CERTIFICATE = 2  # the full certificate (and its digest)


@dataclass(frozen=True)
class SecurityData:
    """A message's security block (gevbev_msgs/SecurityBlock)."""

    signer: SignerKind = SignerKind.NONE
    certificate: bytes = b""
    digest: bytes = b""
    generation_ns: int = 0  # wall clock at signing, ns since the epoch
    signature: bytes = b""


def signed_payload(sender_id: str, generation_ns: int, digest: bytes, body: bytes) -> bytes:
    sender = sender_id.encode()
    return b"".join(
        (_DOMAIN, struct.pack(">H", len(sender)), sender, struct.pack(">Q", generation_ns),
         digest, body)
    )  # fmt: skip


class Signer:
    """Signs the bodies `identity` sends; the full certificate once per certificate_period_s."""

    def __init__(self, identity: Identity, *, certificate_period_s: float = 1.0) -> None:
        self.identity = identity
        self.period_ns = int(certificate_period_s * 1e9)
        self._certificate = identity.certificate.encode()
        self._digest = identity.certificate.digest()
        self._last_full_ns: int | None = None

    @property
    def sender_id(self) -> str:
        return self.identity.certificate.subject

    def sign(self, body: bytes, now_ns: int | None = None) -> SecurityData:
        now = time.time_ns() if now_ns is None else now_ns
        full = self._last_full_ns is None or now - self._last_full_ns >= self.period_ns
        if full:
            self._last_full_ns = now
        payload = signed_payload(self.sender_id, now, self._digest, body)
        return SecurityData(
            SignerKind.CERTIFICATE if full else SignerKind.DIGEST,
            self._certificate if full else b"",
            self._digest,
            now,
            sign(self.identity.key, payload),
        )


@dataclass(frozen=True)
class TrustPolicy:
    """The verifier's limits. Memory: at most max_certificates learned certificates,
    max_senders rate buckets and max_seen replay keys (each well under 1 kB)."""

    past_window_s: float = 5.0  # generation time at most this old ...
    future_window_s: float = 1.0  # ... and at most this far ahead (clock skew)
    rate_hz: float = 100.0  # accepted messages per sender per second (burst: 2 s worth)
    verify_budget_hz: float = 2000.0  # ECDSA verifications per second, all senders together
    max_certificates: int = 1024
    max_senders: int = 1024
    max_seen: int = 65536


class Verifier:
    """Checks signed messages against one CA."""

    def __init__(self, ca: Certificate, policy: TrustPolicy | None = None) -> None:
        if ca.kind is not CertKind.CA:
            raise TrustError(f"certificate of {ca.subject!r} is not a CA's")
        self.ca, self.ca_digest = ca, ca.digest()
        self.policy = p = policy or TrustPolicy()
        self.replay = ReplayWindow(
            int(p.past_window_s * 1e9), int(p.future_window_s * 1e9), max_entries=p.max_seen
        )
        self.rate = RateLimiter(p.rate_hz, 2 * p.rate_hz, max_keys=p.max_senders)
        self.budget = RateLimiter(p.verify_budget_hz, p.verify_budget_hz / 10, max_keys=1)
        self._known: OrderedDict[bytes, Certificate] = OrderedDict()  # digest -> certificate

    def check(
        self,
        sender_id: str,
        key: Hashable,
        body: bytes,
        security: SecurityData,
        now_ns: int | None = None,
    ) -> Reason | None:
        """None when the message is authentic and fresh (its key is then remembered), else
        why not. key: what a replay repeats (the request's seq, ...)."""
        now = time.time_ns() if now_ns is None else now_ns
        sec = security
        if sec.signer is SignerKind.NONE:
            return Reason.UNSIGNED
        if (reason := self.replay.check(sender_id, key, sec.generation_ns, now)) is not None:
            return reason
        if not self.budget.allow(None, now / 1e9):
            return Reason.OVER_BUDGET
        cert = self._certificate(sec, now)
        if isinstance(cert, Reason):
            return cert
        if cert.subject != sender_id:
            return Reason.SENDER_MISMATCH
        payload = signed_payload(sender_id, sec.generation_ns, sec.digest, body)
        if not verify(cert.public_key, payload, sec.signature):
            return Reason.BAD_SIGNATURE
        self.replay.accept(sender_id, key, sec.generation_ns, now)
        if not self.rate.allow(sender_id, now / 1e9):
            return Reason.RATE_LIMITED
        return None

    def _certificate(self, sec: SecurityData, now: int) -> Certificate | Reason:
        """The signer's certificate, checked against the CA once and then known by digest."""
        if len(sec.digest) != DIGEST_BYTES:
            return Reason.BAD_CERTIFICATE
        cert = self._known.get(sec.digest)
        if cert is None:
            if sec.signer is not SignerKind.CERTIFICATE:
                return Reason.UNKNOWN_CERTIFICATE
            try:
                cert = Certificate.decode(sec.certificate)
            except TrustError:
                return Reason.BAD_CERTIFICATE
            if cert.digest() != sec.digest or cert.kind is not CertKind.VEHICLE:
                return Reason.BAD_CERTIFICATE
            if cert.issuer != self.ca_digest or not verify(
                self.ca.public_key, cert.to_be_signed(), cert.signature
            ):
                return Reason.UNKNOWN_CERTIFICATE
            self._known[sec.digest] = cert
            while len(self._known) > self.policy.max_certificates:
                self._known.popitem(last=False)
        else:
            self._known.move_to_end(sec.digest)
        if not (cert.valid_at(now / 1e9) and self.ca.valid_at(now / 1e9)):
            return Reason.EXPIRED_CERTIFICATE
        return cert
