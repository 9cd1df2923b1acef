from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from gevbev_core.trust import (
    Gate,
    Reason,
    SecurityData,
    SecurityMode,
    Signer,
    SignerKind,
    TrustError,
    TrustPolicy,
    Verifier,
    init_ca,
    issue,
    load_ca,
    load_identity,
)

T0 = 1_800_000_000 * 10**9  # ns; inside every test certificate's validity
BODY = b"\x01\x00\x00\x00 the exact CDR of a message body"


def signer(keys_dir: Path, vid: str = "650", period_s: float = 1.0) -> Signer:
    return Signer(load_identity(keys_dir, vid), certificate_period_s=period_s)


@pytest.fixture
def verifier(keys_dir: Path) -> Verifier:
    return Verifier(load_ca(keys_dir))


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("t") / "k"
    init_ca(d, now_s=T0 / 1e9 - 10)
    issue(d, "650", now_s=T0 / 1e9 - 10, validity_s=100)
    return d


def test_signed_message_verifies_and_certificate_is_sent_once_a_second(store: Path) -> None:
    s, v = signer(store), Verifier(load_ca(store))
    first = s.sign(BODY, now_ns=T0)
    second = s.sign(BODY, now_ns=T0 + 10**8)
    third = s.sign(BODY, now_ns=T0 + 10**9)
    assert first.signer is SignerKind.CERTIFICATE and len(first.certificate) == 119
    assert second.signer is SignerKind.DIGEST and second.certificate == b""
    assert third.signer is SignerKind.CERTIFICATE
    assert len(first.signature) == 64 and len(first.digest) == 8
    assert v.check("650", 1, BODY, first, now_ns=T0) is None
    assert v.check("650", 2, BODY, second, now_ns=T0 + 10**8) is None  # digest now known
    # a verifier that missed the certificate cannot check the digest-only message
    assert Verifier(load_ca(store)).check("650", 2, BODY, second, now_ns=T0) is (
        Reason.UNKNOWN_CERTIFICATE
    )


def test_every_refusal_reason(store: Path, keys_dir: Path) -> None:
    s, v = signer(store), Verifier(load_ca(store))
    sec = s.sign(BODY, now_ns=T0)
    cases = [
        ("650", 1, BODY, SecurityData(), T0, Reason.UNSIGNED),
        ("650", 2, BODY + b"!", sec, T0, Reason.BAD_SIGNATURE),
        ("651", 3, BODY, sec, T0, Reason.SENDER_MISMATCH),
        ("650", 4, BODY, sec, T0 + 6 * 10**9, Reason.STALE),  # older than the 5 s window
        ("650", 5, BODY, sec, T0 - 2 * 10**9, Reason.STALE),  # from the future
        ("650", 6, BODY, dataclasses.replace(sec, signature=bytes(64)), T0, Reason.BAD_SIGNATURE),
        ("650", 8, BODY, dataclasses.replace(sec, digest=b"1234"), T0, Reason.BAD_CERTIFICATE),
    ]
    for sender, key, body, security, now, reason in cases:
        assert v.check(sender, key, body, security, now_ns=now) is reason, (key, reason)
    garbled = dataclasses.replace(sec, certificate=b"\x01")
    assert Verifier(load_ca(store)).check("650", 7, BODY, garbled, now_ns=T0) is (
        Reason.BAD_CERTIFICATE
    )
    assert v.check("650", 9, BODY, sec, now_ns=T0) is None
    assert v.check("650", 9, BODY, sec, now_ns=T0) is Reason.REPLAY  # a seen key
    # a certificate of another CA (same vehicle id) is unknown here
    foreign = signer(keys_dir, "650").sign(BODY, now_ns=T0)
    assert v.check("650", 10, BODY, foreign, now_ns=T0) is Reason.UNKNOWN_CERTIFICATE
    # expired: the certificate is valid for 100 s
    late = T0 + 200 * 10**9
    assert v.check("650", 11, BODY, s.sign(BODY, now_ns=late + 10**10), now_ns=late + 10**10) is (
        Reason.EXPIRED_CERTIFICATE
    )


def test_rate_limit_per_sender_and_verify_budget(store: Path) -> None:
    policy = TrustPolicy(rate_hz=10.0, verify_budget_hz=1000.0)
    s, v = signer(store, period_s=0.0), Verifier(load_ca(store), policy)
    got = [v.check("650", i, BODY, s.sign(BODY, now_ns=T0), now_ns=T0) for i in range(25)]
    assert got[:20] == [None] * 20  # burst: 2 s worth
    assert got[20:] == [Reason.RATE_LIMITED] * 5
    # one second later 10 more tokens
    later = [v.check("650", 100 + i, BODY, s.sign(BODY, now_ns=T0 + 10**9), now_ns=T0 + 10**9)
             for i in range(11)]  # fmt: skip
    assert later.count(None) == 10
    # the budget of verifications is spent before any ECDSA verify: 100 tokens at 1 kHz
    flood = [v.check("999", 1000 + i, BODY, s.sign(BODY, now_ns=T0), now_ns=T0 + 2 * 10**9)
             for i in range(150)]  # fmt: skip
    assert flood.count(Reason.OVER_BUDGET) == 50 and flood.count(Reason.SENDER_MISMATCH) == 100


def test_gate_modes(store: Path) -> None:
    unsigned = SecurityData()
    enforce = Gate.open("enforce", store, "650")
    assert enforce.admit("650", 1, BODY, unsigned) is Reason.UNSIGNED
    assert enforce.rejected.as_dict() == {"unsigned": 1}
    sign = Gate.open("sign", store, "650")
    assert sign.admit("650", 1, BODY, unsigned) is None  # admitted, but flagged
    assert sign.flagged.as_dict() == {"unsigned": 1} and sign.rejected.total() == 0
    off = Gate.open("off", "", "650")
    assert off.admit("650", 1, BODY, unsigned) is None and off.sign(BODY) == SecurityData()
    assert off.summary() == {"mode": "off", "rejected": {}, "flagged": {}}
    assert enforce.sign(BODY).signer is SignerKind.CERTIFICATE
    with pytest.raises(TrustError, match="off, sign or enforce"):
        Gate.open("strict", store, "650")
    with pytest.raises(TrustError, match="keys_dir"):
        Gate.open("enforce", "", "650")
    with pytest.raises(TrustError, match="gevbev keys"):
        Gate.open("enforce", store, "641")  # no key of that vehicle there
    assert SecurityMode("enforce") is SecurityMode.ENFORCE
    assert SecurityMode.parse("False", "-p security:=off") is SecurityMode.OFF  # YAML 1.1
