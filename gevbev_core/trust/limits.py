"""Bounded per-sender state: a token-bucket rate limiter and the replay window."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Hashable

from gevbev_core.trust.reasons import Reason

__all__ = ["RateLimiter", "ReplayWindow"]


class RateLimiter:
    """Token buckets by key: `rate` tokens per second, at most `burst`; the `max_keys` most
    recently used keys are kept (memory: O(max_keys))."""

    def __init__(self, rate: float, burst: float, *, max_keys: int = 1024) -> None:
        if rate <= 0 or burst < 1:
            raise ValueError(f"RateLimiter: rate {rate} must be > 0 and burst {burst} >= 1")
        self.rate, self.burst, self.max_keys = rate, burst, max_keys
        self._buckets: OrderedDict[Hashable, tuple[float, float]] = OrderedDict()

    def allow(self, key: Hashable, now_s: float) -> bool:
        """Take one token of `key`'s bucket at now_s; False when it is empty."""
        tokens, last = self._buckets.pop(key, (self.burst, now_s))
        tokens = min(self.burst, tokens + max(0.0, now_s - last) * self.rate)
        ok = tokens >= 1.0
        self._buckets[key] = (tokens - 1.0 if ok else tokens, now_s)
        while len(self._buckets) > self.max_keys:
            self._buckets.popitem(last=False)
        return ok

    def __len__(self) -> int:
        return len(self._buckets)


class ReplayWindow:
    """Message keys seen per sender within a window of generation times.

    A message is fresh when its generation time lies within [now - past_ns, now + future_ns]
    and its (sender, key) was not accepted before. Accepted keys are kept until their
    generation time leaves the window, or while there are at most max_entries; anything older
    than the window is refused as stale, so forgetting it loses no replay.
    """

    def __init__(self, past_ns: int, future_ns: int, *, max_entries: int = 65536) -> None:
        self.past_ns, self.future_ns, self.max_entries = past_ns, future_ns, max_entries
        self._seen: OrderedDict[tuple[str, Hashable], int] = OrderedDict()

    def fresh(self, generation_ns: int, now_ns: int) -> bool:
        return now_ns - self.past_ns <= generation_ns <= now_ns + self.future_ns

    def check(self, sender: str, key: Hashable, generation_ns: int, now_ns: int) -> Reason | None:
        if not self.fresh(generation_ns, now_ns):
            return Reason.STALE
        if (sender, key) in self._seen:
            return Reason.REPLAY
        return None

    def accept(self, sender: str, key: Hashable, generation_ns: int, now_ns: int) -> None:
        self._seen[(sender, key)] = generation_ns
        horizon = now_ns - self.past_ns
        while self._seen and (
            len(self._seen) > self.max_entries or next(iter(self._seen.values())) < horizon
        ):
            self._seen.popitem(last=False)

    def __len__(self) -> int:
        return len(self._seen)
