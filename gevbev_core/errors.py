"""Named exceptions of gevbev_core: each says what was wrong, where, and what to do."""


class GevbevError(Exception):
    """Base of all gevbev errors."""


class DataFormatError(GevbevError):
    """A dataset file (PCD, YAML, PNG, bin) is missing, corrupt or not in the expected layout."""


class ConfigError(GevbevError):
    """A configuration value is missing, of the wrong type or out of range."""


class CpmDecodeError(GevbevError):
    """A CPM byte string or message cannot be decoded (truncated, inconsistent, out of grid)."""
