"""Small evidence fields and scenes for the CPM tests (slow and obviously correct)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter


@dataclass
class BoxField:
    """Evidence value(x, y) inside the box [x0, x1] x [y0, y1] of its own frame, none outside."""

    x0: float
    x1: float
    y0: float
    y1: float
    value: Callable[[float, float], tuple[float, float]] = lambda x, y: (1.0, 2.0)

    def observed(self, q: np.ndarray) -> np.ndarray:
        return np.array(
            [self.x0 <= x <= self.x1 and self.y0 <= y <= self.y1 for x, y in q], dtype=bool
        )

    def draw(self, q: np.ndarray) -> np.ndarray:
        out = np.zeros((len(q), 2), np.float32)
        for i, (x, y) in enumerate(q):
            if self.x0 <= x <= self.x1 and self.y0 <= y <= self.y1:
                out[i] = self.value(float(x), float(y))
        return out


@dataclass
class GaussianField:
    """GevBEV evidence: sum over centres within nu of o_k * exp(-0.5 * (dx^2 + dy^2) / s^2)."""

    centers: np.ndarray  # [N, 2]
    evidence: np.ndarray  # [N, 2]
    sigma: float = 0.6
    nu: float = 2.0

    def observed(self, q: np.ndarray) -> np.ndarray:
        out = np.zeros(len(q), bool)
        for i, (x, y) in enumerate(q):
            out[i] = any(math.hypot(x - cx, y - cy) < self.nu for cx, cy in self.centers)
        return out

    def draw(self, q: np.ndarray) -> np.ndarray:
        out = np.zeros((len(q), 2), np.float64)
        for i, (x, y) in enumerate(q):
            for (cx, cy), o in zip(self.centers, self.evidence, strict=True):
                d2 = (x - cx) ** 2 + (y - cy) ** 2
                if d2 < self.nu**2:
                    out[i] += o * math.exp(-0.5 * d2 / self.sigma**2)
        return out.astype(np.float32)


def rigid(yaw_deg: float, tx: float, ty: float) -> np.ndarray:
    """4x4 float64 rotation about z by yaw_deg, then translation (tx, ty, 0)."""
    a = math.radians(yaw_deg)
    t = np.eye(4)
    t[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    t[:2, 3] = [tx, ty]
    return t


def smooth_noise(rng: np.random.Generator, h: int, w: int, sigma: float) -> np.ndarray:
    """float64[h*w], unit-variance spatially smooth noise (row-major)."""
    x = gaussian_filter(rng.standard_normal((h, w)), sigma)
    return (x / x.std()).ravel()


def plausible_layer(
    rng: np.random.Generator, h: int = 250, w: int = 250
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(request bool[h*w], answered cells uint32[K], evidence float32[K, 2]): blob-shaped
    request, a coop's disc-shaped observed area with holes, evidence smooth in space that
    falls off with the distance from the coop and is exactly zero for fg in places."""
    req = smooth_noise(rng, h, w, 8) > 0.0
    yy, xx = np.mgrid[0:h, 0:w]
    cx, cy = rng.uniform(0.25, 0.75, 2) * (w, h)
    d = np.hypot(xx - cx, yy - cy).ravel()
    obs = (d < 0.28 * (h + w)) & (smooth_noise(rng, h, w, 6) > -0.8)
    cells = np.flatnonzero(req & obs).astype(np.uint32)
    fall = np.exp(-d / 60.0)
    e_fg = (
        np.exp(1.5 * smooth_noise(rng, h, w, 4) + 1.0) * fall * (smooth_noise(rng, h, w, 5) > 0.3)
    )
    e_bg = np.exp(1.5 * smooth_noise(rng, h, w, 4) + 2.0) * fall
    return req, cells, np.stack([e_fg, e_bg], 1)[cells].astype(np.float32)
