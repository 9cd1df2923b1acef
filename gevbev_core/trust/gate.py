"""A node's trust checks in its security mode: what it admits, refuses and counts."""

from __future__ import annotations

import time
from collections.abc import Hashable
from pathlib import Path

from gevbev_core.cpm.select import CpmRequestData, CpmResponseData
from gevbev_core.trust.errors import TrustError
from gevbev_core.trust.keystore import load_ca, load_identity
from gevbev_core.trust.plausibility import PlausibilityLimits, check_response
from gevbev_core.trust.reasons import Reason, Tally
from gevbev_core.trust.signing import SecurityData, SecurityMode, Signer, TrustPolicy, Verifier

__all__ = ["Gate"]


class Gate:
    """Security of one vehicle's node. off: nothing is signed or checked. sign: outgoing
    messages are signed, incoming ones checked and every failure counted in `flagged`, all
    admitted. enforce: signed, checked, failures refused and counted in `rejected`."""

    def __init__(
        self,
        mode: SecurityMode,
        signer: Signer | None = None,
        verifier: Verifier | None = None,
        limits: PlausibilityLimits | None = None,
    ) -> None:
        if mode is not SecurityMode.OFF and (signer is None or verifier is None):
            raise TrustError(f"security {mode.value} needs a signer and a verifier")
        self.mode, self.signer, self.verifier = mode, signer, verifier
        self.limits = limits or PlausibilityLimits()
        self.rejected, self.flagged = Tally(), Tally()

    @staticmethod
    def open(
        mode: str,
        keys_dir: str | Path,
        vehicle_id: str,
        *,
        policy: TrustPolicy | None = None,
        limits: PlausibilityLimits | None = None,
    ) -> Gate:
        """The gate of `vehicle_id` with its identity and CA from the key store keys_dir
        (not read when mode is off); TrustError naming what is missing."""
        m = SecurityMode.parse(mode, "parameter security")
        if m is SecurityMode.OFF:
            return Gate(m, limits=limits)
        if not str(keys_dir):
            raise TrustError(
                f"security {m.value} needs parameter keys_dir (gevbev keys init DIR, then "
                f"gevbev keys issue DIR --vehicle {vehicle_id})"
            )
        identity = load_identity(Path(keys_dir), vehicle_id)
        return Gate(m, Signer(identity), Verifier(load_ca(Path(keys_dir)), policy), limits)

    @property
    def checking(self) -> bool:
        return self.mode is not SecurityMode.OFF

    def sign(self, body: bytes) -> SecurityData:
        """The security block of an outgoing body (an empty one when off)."""
        return SecurityData() if self.signer is None else self.signer.sign(body)

    def refuse(self, reason: Reason) -> bool:
        """Count a failed check; True when the message must be dropped (enforce)."""
        if self.mode is SecurityMode.ENFORCE:
            self.rejected.add(reason)
            return True
        if self.mode is SecurityMode.SIGN:
            self.flagged.add(reason)
        return False

    def precheck(self, generation_ns: int | None) -> Reason | None:
        """Enforce only, before anything is parsed: a message without a 64-byte signature
        at its end (generation_ns None) is unsigned, one whose generation time lies outside
        the window is stale; the reason it is refused (counted), or None."""
        if self.mode is not SecurityMode.ENFORCE or self.verifier is None:
            return None
        if generation_ns is None:
            reason = Reason.UNSIGNED
        elif not self.verifier.replay.fresh(generation_ns, time.time_ns()):
            reason = Reason.STALE
        else:
            return None
        self.refuse(reason)
        return reason

    def admit(
        self, sender_id: str, key: Hashable, body: bytes, security: SecurityData
    ) -> Reason | None:
        """Signature, freshness and rate checks of one incoming message: the reason it is
        refused, or None when it is admitted (always None unless enforcing)."""
        if self.verifier is None:
            return None
        reason = self.verifier.check(sender_id, key, body, security)
        return reason if reason is not None and self.refuse(reason) else None

    def plausible(self, response: CpmResponseData, request: CpmRequestData) -> Reason | None:
        """Plausibility of a decoded response: the reason it is refused, or None."""
        if not self.checking:
            return None
        reason = check_response(response, request, self.limits)
        return reason if reason is not None and self.refuse(reason) else None

    def summary(self) -> dict[str, object]:
        """{mode, rejected: {reason: n}, flagged: {reason: n}} for logs and the demo JSON."""
        return {
            "mode": self.mode.value,
            "rejected": self.rejected.as_dict(),
            "flagged": self.flagged.as_dict(),
        }
