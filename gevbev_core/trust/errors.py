"""The trust package's error: a key store, certificate or signature that cannot be used."""

from gevbev_core.errors import GevbevError


class TrustError(GevbevError):
    """A certificate or key is malformed, missing or refused; the message says which and why."""
