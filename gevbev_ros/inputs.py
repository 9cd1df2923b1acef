"""A node's inputs decoded: a message that does not decode is counted and logged, and the node
goes on (one bad message never stops it)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

from gevbev_core.errors import GevbevError

__all__ = ["DECODE_ERRORS", "Decoder"]

T = TypeVar("T")

#: what the bridge's decoders raise on a bad message (CloudFormatError is a ValueError)
DECODE_ERRORS: tuple[type[Exception], ...] = (ValueError, GevbevError)


class Decoder:
    """Decodes a node's messages, counting each failure in `counters` and logging it."""

    def __init__(self, counters: Any, log: Any) -> None:
        self.counters, self.log = counters, log

    def __call__(
        self, decode: Callable[[Any], T], msg: Any, counter: str, what: str, *,
        errors: tuple[type[Exception], ...] = DECODE_ERRORS,
    ) -> T | None:  # fmt: skip
        """decode(msg); None after adding 1 to `counter` and logging "<what>: <why>" as an
        error when it raises one of `errors`."""
        try:
            return decode(msg)
        except errors as exc:
            self.counters.add(counter)
            self.log.error(f"{what}: {exc}")
            return None
