"""The compact certificate: a P-256 public key bound to a vehicle id and a validity window.

In the spirit of IEEE 1609.2 / ETSI TS 103 097 explicit certificates, much reduced (layout in
docs/security.md). All integers big-endian:

    version      u8      CERT_VERSION
    kind         u8      CertKind: 0 CA (self-signed root), 1 vehicle
    subject_len  u8      1..255
    subject      utf-8   the vehicle id (kind 1) or the CA's name (kind 0)
    issuer       8 B     HashedId8 of the issuing CA's certificate (zeros for a root)
    valid_from   u32     seconds since the Unix epoch, inclusive
    valid_until  u32     seconds since the Unix epoch, exclusive
    public_key   33 B    SEC1 compressed point on P-256
    signature    64 B    ECDSA P-256 / SHA-256 r || s by the issuer over all bytes before it

HashedId8 of a certificate: the last 8 bytes of SHA-256 over its whole encoding (as 1609.2).
A vehicle certificate of id "641" is 119 bytes.
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass
from enum import IntEnum

from gevbev_core.trust.errors import TrustError

__all__ = ["CERT_VERSION", "CertKind", "Certificate", "hashed_id8"]

CERT_VERSION = 1
KEY_BYTES = 33
SIGNATURE_BYTES = 64
DIGEST_BYTES = 8
_TAIL = struct.Struct(">8sII33s")


class CertKind(IntEnum):
    CA = 0
    VEHICLE = 1


def hashed_id8(data: bytes) -> bytes:
    """The last 8 bytes of SHA-256(data): a certificate's short name."""
    return hashlib.sha256(data).digest()[-DIGEST_BYTES:]


@dataclass(frozen=True)
class Certificate:
    """One certificate; signature empty until the issuer signed to_be_signed()."""

    kind: CertKind
    subject: str
    issuer: bytes  # HashedId8 of the issuer's certificate; 8 zero bytes for a root
    valid_from: int  # s since the epoch, inclusive
    valid_until: int  # s since the epoch, exclusive
    public_key: bytes  # 33-byte compressed P-256 point
    signature: bytes = b""  # 64-byte r || s

    def __post_init__(self) -> None:
        subject = self.subject.encode()
        if not 1 <= len(subject) <= 255:
            raise TrustError(f"certificate subject {self.subject!r}: 1 to 255 UTF-8 bytes")
        if len(self.issuer) != DIGEST_BYTES or len(self.public_key) != KEY_BYTES:
            raise TrustError("certificate: issuer must be 8 bytes, public_key 33 bytes")
        if self.signature and len(self.signature) != SIGNATURE_BYTES:
            raise TrustError(f"certificate: signature must be {SIGNATURE_BYTES} bytes")
        if not 0 <= self.valid_from < self.valid_until < 2**32:
            raise TrustError(
                f"certificate validity [{self.valid_from}, {self.valid_until}) is empty or "
                "outside u32 seconds"
            )

    def to_be_signed(self) -> bytes:
        subject = self.subject.encode()
        head = bytes([CERT_VERSION, int(self.kind), len(subject)]) + subject
        return head + _TAIL.pack(self.issuer, self.valid_from, self.valid_until, self.public_key)

    def encode(self) -> bytes:
        if not self.signature:
            raise TrustError(f"certificate of {self.subject!r} is not signed")
        return self.to_be_signed() + self.signature

    def digest(self) -> bytes:
        """HashedId8 of the encoded certificate."""
        return hashed_id8(self.encode())

    def valid_at(self, t_s: float) -> bool:
        return self.valid_from <= t_s < self.valid_until

    @staticmethod
    def decode(data: bytes) -> Certificate:
        """The certificate of `data`; TrustError naming what is malformed."""
        if len(data) < 3:
            raise TrustError(f"certificate: {len(data)} bytes, too short")
        version, kind, n = data[0], data[1], data[2]
        if version != CERT_VERSION:
            raise TrustError(f"certificate: version {version}, this reader knows {CERT_VERSION}")
        if kind not in (k.value for k in CertKind):
            raise TrustError(f"certificate: unknown kind {kind}")
        size = 3 + n + _TAIL.size + SIGNATURE_BYTES
        if len(data) != size:
            raise TrustError(f"certificate: {len(data)} bytes, its subject length says {size}")
        try:
            subject = data[3 : 3 + n].decode()
        except UnicodeDecodeError as exc:
            raise TrustError("certificate: subject is not UTF-8") from exc
        issuer, start, until, key = _TAIL.unpack_from(data, 3 + n)
        return Certificate(
            CertKind(kind), subject, issuer, start, until, key, data[size - SIGNATURE_BYTES :]
        )
