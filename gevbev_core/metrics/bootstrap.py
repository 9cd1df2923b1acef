"""Bootstrap over frames: resampling weights and percentile intervals of pooled metrics."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["BOOTSTRAP_SAMPLES", "BOOTSTRAP_SEED", "CI_LEVEL", "frame_weights", "percentile_ci"]

#: Resampled sets of frames per interval, the seed of their draw, the interval's coverage.
BOOTSTRAP_SAMPLES = 1000
BOOTSTRAP_SEED = 0
CI_LEVEL = 0.95


def frame_weights(
    frames: int, samples: int = BOOTSTRAP_SAMPLES, seed: int = BOOTSTRAP_SEED
) -> NDArray[np.int64]:
    """Int64[samples, frames]: how often each frame is drawn when `frames` frames are drawn
    with replacement, once per bootstrap sample (numpy Generator seeded with `seed`)."""
    if frames < 0 or samples < 1:
        raise ValueError(f"frame_weights: need frames >= 0, samples >= 1: {frames}, {samples}")
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, max(frames, 1), (samples, frames))
    out = np.zeros((samples, frames), np.int64)
    np.add.at(out, (np.arange(samples)[:, None], draws), 1)
    return out


def percentile_ci(values: NDArray[np.floating], level: float = CI_LEVEL) -> tuple[float, float]:
    """(lo, hi): the (1 - level) / 2 and (1 + level) / 2 quantiles of the finite values (a
    percentile bootstrap interval); (nan, nan) when none is finite."""
    v = np.asarray(values, np.float64).ravel()
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return float("nan"), float("nan")
    lo, hi = np.quantile(v, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)
