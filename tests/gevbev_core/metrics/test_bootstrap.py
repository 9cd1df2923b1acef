"""Bootstrap over frames: the draws and the percentile interval."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gevbev_core.metrics.bootstrap import frame_weights, percentile_ci


def test_frame_weights_draw_with_replacement_and_are_seeded():
    w = frame_weights(7, 500, seed=3)
    assert w.shape == (500, 7) and (w.sum(axis=1) == 7).all() and (w >= 0).all()
    np.testing.assert_array_equal(w, frame_weights(7, 500, seed=3))
    assert not np.array_equal(w, frame_weights(7, 500, seed=4))
    # Each frame is drawn once per sample on average; some samples leave frames out.
    assert w.mean() == pytest.approx(1.0, abs=0.05) and (w == 0).any()
    assert frame_weights(0, 5).shape == (5, 0)
    with pytest.raises(ValueError, match="samples"):
        frame_weights(3, 0)


def test_percentile_interval():
    v = np.arange(1001, dtype=np.float64)
    assert percentile_ci(v) == pytest.approx((25.0, 975.0))
    assert percentile_ci(np.r_[v, np.nan]) == pytest.approx((25.0, 975.0))
    lo, hi = percentile_ci(np.array([np.nan]))
    assert math.isnan(lo) and math.isnan(hi)


def test_interval_covers_a_known_mean():
    """A pooled mean of 40 noisy frames: the interval holds the true mean in about 95 % of
    repeated experiments (here: in at least 85 of 100)."""
    rng = np.random.default_rng(0)
    hits = 0
    for _ in range(100):
        x = rng.normal(0.6, 0.1, 40)
        boot = frame_weights(40, 400, seed=int(rng.integers(1 << 30))) @ x / 40
        lo, hi = percentile_ci(boot)
        hits += lo <= 0.6 <= hi
    assert hits >= 85
