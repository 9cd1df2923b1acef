from __future__ import annotations

import pytest

from gevbev_core.trust import Reason
from gevbev_core.trust.limits import RateLimiter, ReplayWindow


def test_token_bucket_refills_at_its_rate_and_forgets_old_keys() -> None:
    r = RateLimiter(rate=5.0, burst=3, max_keys=2)
    assert [r.allow("a", 0.0) for _ in range(4)] == [True, True, True, False]
    assert r.allow("a", 0.1) is False  # 0.5 token
    assert r.allow("a", 0.2) is True  # 1.0 token
    r.allow("b", 0.2)
    r.allow("c", 0.2)
    assert len(r) == 2  # "a" forgotten: bounded memory
    assert r.allow("a", 0.2) is True  # a fresh bucket
    with pytest.raises(ValueError):
        RateLimiter(rate=0.0, burst=1)


def test_replay_window_is_bounded_by_time_and_size() -> None:
    w = ReplayWindow(past_ns=100, future_ns=10, max_entries=3)
    assert w.check("650", 1, 1000, 1000) is None
    w.accept("650", 1, 1000, 1000)
    assert w.check("650", 1, 1000, 1000) is Reason.REPLAY
    assert w.check("659", 1, 1000, 1000) is None  # keys are per sender
    assert w.check("650", 2, 899, 1000) is Reason.STALE
    assert w.check("650", 2, 1011, 1000) is Reason.STALE
    for k in range(2, 6):
        w.accept("650", k, 1000, 1000)
    assert len(w) == 3
    w.accept("650", 9, 1150, 1150)  # the others' generation time left the window
    assert len(w) == 1
