"""The demo key store on disk: a CA, vehicle key pairs and their certificates.

    DIR/ca.key  DIR/ca.cert                      the demo CA (PEM PKCS#8 key, compact cert)
    DIR/vehicles/<id>.key  DIR/vehicles/<id>.cert  one vehicle's key pair and certificate

Private keys are written unencrypted with mode 0600: a demo, not a production HSM.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

from gevbev_core.trust.certificate import Certificate, CertKind
from gevbev_core.trust.ecdsa import (
    PrivateKey,
    generate_key,
    private_key_from_pem,
    private_key_to_pem,
    public_key_bytes,
    sign,
)
from gevbev_core.trust.errors import TrustError

__all__ = ["Identity", "init_ca", "issue", "load_ca", "load_identity", "vehicle_ids"]

CA_VALIDITY_S = 365 * 86400
VEHICLE_VALIDITY_S = 7 * 86400  # short-lived, like a pseudonym certificate
_ROOT = bytes(8)


@dataclass(frozen=True)
class Identity:
    """A signer: its certificate and private key."""

    certificate: Certificate
    key: PrivateKey


def _write(path: Path, data: bytes, private: bool = False) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    tmp.replace(path)


def _read(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise TrustError(f"{path}: no {what} (create it: gevbev keys init / issue)") from None


def init_ca(directory: Path, name: str = "gevbev demo CA", *, validity_s: int = CA_VALIDITY_S,
            now_s: float | None = None) -> Certificate:  # fmt: skip
    """Create DIR with a new self-signed CA; TrustError if DIR already holds one."""
    directory = Path(directory)
    if (directory / "ca.key").exists():
        raise TrustError(f"{directory / 'ca.key'} exists: use another directory or remove it")
    directory.mkdir(parents=True, exist_ok=True)
    key = generate_key()
    start = int(now_s if now_s is not None else time.time())
    cert = Certificate(CertKind.CA, name, _ROOT, start, start + validity_s, public_key_bytes(key))
    cert = replace(cert, signature=sign(key, cert.to_be_signed()))
    _write(directory / "ca.key", private_key_to_pem(key), private=True)
    _write(directory / "ca.cert", cert.encode())
    return cert


def load_ca(directory: Path) -> Certificate:
    path = Path(directory) / "ca.cert"
    cert = Certificate.decode(_read(path, "CA certificate"))
    if cert.kind is not CertKind.CA:
        raise TrustError(f"{path}: not a CA certificate")
    return cert


def issue(directory: Path, vehicle_id: str, *, validity_s: int = VEHICLE_VALIDITY_S,
          now_s: float | None = None) -> Certificate:  # fmt: skip
    """A new key pair and CA-signed certificate for `vehicle_id` in DIR/vehicles/ (replacing
    an older one of that id)."""
    directory = Path(directory)
    if not vehicle_id or "/" in vehicle_id or vehicle_id.startswith("."):
        raise TrustError(f"vehicle id {vehicle_id!r}: must be non-empty, without '/'")
    ca = load_ca(directory)
    ca_key = private_key_from_pem(_read(directory / "ca.key", "CA key"), str(directory / "ca.key"))
    start = int(now_s if now_s is not None else time.time())
    until = min(start + validity_s, ca.valid_until)
    key = generate_key()
    cert = Certificate(
        CertKind.VEHICLE, vehicle_id, ca.digest(), start, until, public_key_bytes(key)
    )
    cert = replace(cert, signature=sign(ca_key, cert.to_be_signed()))
    out = directory / "vehicles"
    out.mkdir(exist_ok=True)
    _write(out / f"{vehicle_id}.key", private_key_to_pem(key), private=True)
    _write(out / f"{vehicle_id}.cert", cert.encode())
    return cert


def load_identity(directory: Path, vehicle_id: str) -> Identity:
    """The key pair and certificate of `vehicle_id`; TrustError if missing or not matching."""
    base = Path(directory) / "vehicles" / vehicle_id
    cert_path, key_path = base.with_suffix(".cert"), base.with_suffix(".key")
    cert = Certificate.decode(_read(cert_path, f"certificate of vehicle {vehicle_id}"))
    key = private_key_from_pem(_read(key_path, f"key of vehicle {vehicle_id}"), str(key_path))
    if public_key_bytes(key) != cert.public_key:
        raise TrustError(f"{key_path}: does not belong to {cert_path}")
    if cert.subject != vehicle_id:
        raise TrustError(f"{cert_path}: certificate of {cert.subject!r}, not {vehicle_id!r}")
    return Identity(cert, key)


def vehicle_ids(directory: Path) -> list[str]:
    return sorted(p.stem for p in (Path(directory) / "vehicles").glob("*.cert"))
