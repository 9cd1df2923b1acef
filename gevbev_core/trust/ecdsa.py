"""ECDSA P-256 / SHA-256 through `cryptography`: key pairs, 64-byte r || s signatures."""

from __future__ import annotations

from functools import lru_cache

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.utils import (
    decode_dss_signature,
    encode_dss_signature,
)

from gevbev_core.trust.errors import TrustError

__all__ = [
    "PrivateKey",
    "generate_key",
    "private_key_from_pem",
    "private_key_to_pem",
    "public_key_bytes",
    "sign",
    "verify",
]

PrivateKey = ec.EllipticCurvePrivateKey
_ALGORITHM = ec.ECDSA(hashes.SHA256())


def generate_key() -> PrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def public_key_bytes(key: PrivateKey) -> bytes:
    """The 33-byte SEC1 compressed public point of `key`."""
    return key.public_key().public_bytes(
        serialization.Encoding.X962, serialization.PublicFormat.CompressedPoint
    )


def private_key_to_pem(key: PrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def private_key_from_pem(data: bytes, where: str) -> PrivateKey:
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise TrustError(f"{where}: not an unencrypted PEM private key ({exc})") from exc
    if not isinstance(key, ec.EllipticCurvePrivateKey) or key.curve.name != "secp256r1":
        raise TrustError(f"{where}: not a P-256 key")
    return key


def sign(key: PrivateKey, data: bytes) -> bytes:
    """64-byte r || s signature of `data`."""
    r, s = decode_dss_signature(key.sign(data, _ALGORITHM))
    return r.to_bytes(32, "big") + s.to_bytes(32, "big")


@lru_cache(maxsize=256)
def _public_key(point: bytes) -> ec.EllipticCurvePublicKey:
    return ec.EllipticCurvePublicKey.from_encoded_point(ec.SECP256R1(), point)


def verify(public_key: bytes, data: bytes, signature: bytes) -> bool:
    """True when `signature` (r || s) over `data` verifies with the compressed point
    `public_key`; False for a wrong signature, a malformed one or a point not on the curve."""
    if len(signature) != 64:
        return False
    try:
        key = _public_key(bytes(public_key))
    except ValueError:
        return False
    der = encode_dss_signature(int.from_bytes(signature[:32]), int.from_bytes(signature[32:]))
    try:
        key.verify(der, data, _ALGORITHM)
    except InvalidSignature:
        return False
    return True
