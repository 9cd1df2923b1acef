"""Trust: signed CPMs (ECDSA P-256, compact certificates), replay and rate limits,
plausibility of responses, refusals counted by reason. docs/security.md."""

from gevbev_core.trust.certificate import Certificate, CertKind
from gevbev_core.trust.errors import TrustError
from gevbev_core.trust.gate import Gate
from gevbev_core.trust.keystore import Identity, init_ca, issue, load_ca, load_identity
from gevbev_core.trust.plausibility import PlausibilityLimits, check_response
from gevbev_core.trust.reasons import Reason, Tally
from gevbev_core.trust.signing import (
    SecurityData,
    SecurityMode,
    Signer,
    SignerKind,
    TrustPolicy,
    Verifier,
)

__all__ = [
    "CertKind",
    "Certificate",
    "Gate",
    "Identity",
    "PlausibilityLimits",
    "Reason",
    "SecurityData",
    "SecurityMode",
    "Signer",
    "SignerKind",
    "Tally",
    "TrustError",
    "TrustPolicy",
    "Verifier",
    "check_response",
    "init_ca",
    "issue",
    "load_ca",
    "load_identity",
]
