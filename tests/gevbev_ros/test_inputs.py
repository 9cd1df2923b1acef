"""Decoder: a bad message is counted under its counter and logged with what it was; the rest of
an error's kinds still propagate."""

from __future__ import annotations

from collections.abc import Callable

import pytest

from gevbev_core.errors import CpmDecodeError
from gevbev_ros.inputs import Decoder
from gevbev_ros.params import Counters


class Log:
    def __init__(self) -> None:
        self.errors: list[str] = []

    def error(self, line: str) -> None:
        self.errors.append(line)


def _fail(exc: Exception) -> Callable[[object], object]:
    def decode(_msg: object) -> object:
        raise exc

    return decode


def test_decoder_counts_logs_and_passes_good_messages() -> None:
    counters, log = Counters(), Log()
    decoded = Decoder(counters, log)
    assert decoded(lambda m: m * 2, 21, "bad_x", "x 1") == 42
    assert counters.values == {} and log.errors == []
    assert decoded(_fail(ValueError("3 fields, need 4")), 0, "bad_x", "x 2") is None
    assert decoded(_fail(CpmDecodeError("truncated")), 0, "bad_x", "x 3") is None
    assert counters["bad_x"] == 2
    assert log.errors == ["x 2: 3 fields, need 4", "x 3: truncated"]
    # only the named kinds are caught: a bug elsewhere is not a bad message
    with pytest.raises(KeyError):
        decoded(_fail(KeyError("k")), 0, "bad_x", "x 4")
    assert decoded(_fail(KeyError("k")), 0, "failed", "x 5", errors=(Exception,)) is None
    assert counters["failed"] == 1 and counters["bad_x"] == 2
