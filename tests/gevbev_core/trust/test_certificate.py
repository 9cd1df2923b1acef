from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from gevbev_core.trust import Certificate, CertKind, TrustError, init_ca, issue, load_ca
from gevbev_core.trust.certificate import hashed_id8
from gevbev_core.trust.ecdsa import verify
from gevbev_core.trust.keystore import load_identity, vehicle_ids


def test_roundtrip_layout_and_issuer_signature(keys_dir: Path) -> None:
    ca = load_ca(keys_dir)
    cert = load_identity(keys_dir, "641").certificate
    data = cert.encode()
    assert len(data) == 3 + 3 + 8 + 4 + 4 + 33 + 64 == 119  # documented size for id "641"
    assert data[:6] == bytes([1, CertKind.VEHICLE, 3]) + b"641"
    assert Certificate.decode(data) == cert
    assert cert.issuer == ca.digest() == hashed_id8(ca.encode())
    assert verify(ca.public_key, cert.to_be_signed(), cert.signature)
    assert verify(ca.public_key, ca.to_be_signed(), ca.signature)  # self-signed root
    forged = dataclasses.replace(cert, subject="650")
    assert not verify(ca.public_key, forged.to_be_signed(), forged.signature)
    assert vehicle_ids(keys_dir) == ["641", "650", "666"]


def test_validity_is_bounded_by_the_ca(tmp_path: Path) -> None:
    ca = init_ca(tmp_path / "k", validity_s=3600, now_s=1_000_000)
    cert = issue(tmp_path / "k", "7", validity_s=86400, now_s=1_000_100)
    assert cert.valid_until == ca.valid_until == 1_003_600
    assert cert.valid_at(1_000_100) and not cert.valid_at(1_003_600)
    assert not cert.valid_at(1_000_099)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d[:2], "too short"),
        (lambda d: b"\x02" + d[1:], "version 2"),
        (lambda d: d[:1] + b"\x07" + d[2:], "unknown kind 7"),
        (lambda d: d[:-1], "subject length says"),
        (lambda d: d + b"\x00", "subject length says"),
        (lambda d: d[:3] + b"\xff\xfe\xfd" + d[6:], "not UTF-8"),
    ],
)
def test_malformed_certificates_are_named(keys_dir: Path, mutate, message: str) -> None:
    data = load_identity(keys_dir, "641").certificate.encode()
    with pytest.raises(TrustError, match=message):
        Certificate.decode(mutate(data))


def test_key_store_errors_say_what_to_do(tmp_path: Path, keys_dir: Path) -> None:
    with pytest.raises(TrustError, match="gevbev keys init"):
        load_ca(tmp_path)
    with pytest.raises(TrustError, match="exists"):
        init_ca(keys_dir)
    with pytest.raises(TrustError, match="certificate of vehicle 999"):
        load_identity(keys_dir, "999")
    with pytest.raises(TrustError, match="without '/'"):
        issue(keys_dir, "../x")
    other = tmp_path / "other"
    init_ca(other)
    issue(other, "641")
    (keys_dir / "vehicles" / "tmp.key").write_bytes((other / "vehicles" / "641.key").read_bytes())
    (keys_dir / "vehicles" / "tmp.cert").write_bytes(
        (keys_dir / "vehicles" / "641.cert").read_bytes()
    )
    try:
        with pytest.raises(TrustError, match="does not belong"):
            load_identity(keys_dir, "tmp")
    finally:
        (keys_dir / "vehicles" / "tmp.key").unlink()
        (keys_dir / "vehicles" / "tmp.cert").unlink()
    assert (keys_dir / "ca.key").stat().st_mode & 0o077 == 0
