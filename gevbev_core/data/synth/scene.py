"""Ray-castable scene primitives (boxes, vertical cylinders, spheres) and ground materials."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from gevbev_core.data.types import F64, GridSpec

# Ground and object materials; REFLECTIVITY is the mean diffuse reflectivity in [0, 1].
GRASS, ROAD, SIDEWALK, PARKING, LOT = 0, 1, 2, 3, 4
BUILDING, WALL, FENCE, POLE, TRUNK, CROWN, VEHICLE = 10, 11, 12, 13, 14, 15, 16
REFLECTIVITY = np.zeros(256, np.float64)
REFLECTIVITY[[GRASS, ROAD, SIDEWALK, PARKING, LOT]] = [0.34, 0.20, 0.42, 0.24, 0.38]
REFLECTIVITY[[BUILDING, WALL, FENCE, POLE, TRUNK, CROWN, VEHICLE]] = [
    0.50,
    0.46,
    0.55,
    0.70,
    0.30,
    0.36,
    0.60,
]


def _f64(n: int, k: int) -> F64:
    return np.zeros((n, k), np.float64)


@dataclass(frozen=True)
class Primitives:
    """Solid primitives in the world frame "map" (REP-103, metres, radians).

    boxes float64[B, 7]: cx, cy, cz (centre), l, w, h (full sizes), yaw about +z.
    cylinders float64[C, 5]: cx, cy, r, z0, z1 (vertical, capped at z1).
    spheres float64[S, 4]: cx, cy, cz, r.
    *_refl float64[.]: reflectivity in [0, 1]; *_owner int64[.]: vehicle index or -1 (static).
    """

    boxes: F64 = field(default_factory=lambda: _f64(0, 7))
    box_refl: F64 = field(default_factory=lambda: np.zeros(0))
    box_owner: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    cylinders: F64 = field(default_factory=lambda: _f64(0, 5))
    cyl_refl: F64 = field(default_factory=lambda: np.zeros(0))
    cyl_owner: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    spheres: F64 = field(default_factory=lambda: _f64(0, 4))
    sph_refl: F64 = field(default_factory=lambda: np.zeros(0))
    sph_owner: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))

    def __post_init__(self) -> None:
        for a, r, o, k in (
            (self.boxes, self.box_refl, self.box_owner, 7),
            (self.cylinders, self.cyl_refl, self.cyl_owner, 5),
            (self.spheres, self.sph_refl, self.sph_owner, 4),
        ):
            if a.ndim != 2 or a.shape[1] != k or r.shape != (len(a),) or o.shape != (len(a),):
                raise ValueError(f"Primitives: expected [N, {k}] with [N] refl/owner arrays")

    def __add__(self, other: Primitives) -> Primitives:
        return Primitives(
            np.concatenate([self.boxes, other.boxes]),
            np.concatenate([self.box_refl, other.box_refl]),
            np.concatenate([self.box_owner, other.box_owner]),
            np.concatenate([self.cylinders, other.cylinders]),
            np.concatenate([self.cyl_refl, other.cyl_refl]),
            np.concatenate([self.cyl_owner, other.cyl_owner]),
            np.concatenate([self.spheres, other.spheres]),
            np.concatenate([self.sph_refl, other.sph_refl]),
            np.concatenate([self.sph_owner, other.sph_owner]),
        )

    @property
    def count(self) -> int:
        return len(self.boxes) + len(self.cylinders) + len(self.spheres)


class PrimitiveBuilder:
    """Collects primitives in Python lists (static town building only, never per ray)."""

    def __init__(self) -> None:
        self.b: list[tuple[float, ...]] = []
        self.br: list[float] = []
        self.bo: list[int] = []
        self.c: list[tuple[float, ...]] = []
        self.cr: list[float] = []
        self.co: list[int] = []
        self.s: list[tuple[float, ...]] = []
        self.sr: list[float] = []
        self.so: list[int] = []

    def box(  # noqa: PLR0917
        self,
        cx: float,
        cy: float,
        z0: float,
        length: float,
        width: float,
        height: float,
        yaw: float,
        refl: float,
        owner: int = -1,
    ) -> None:
        self.b.append((cx, cy, z0 + height / 2, length, width, height, yaw))
        self.br.append(refl)
        self.bo.append(owner)

    def cylinder(  # noqa: PLR0917
        self, cx: float, cy: float, r: float, z0: float, z1: float, refl: float, owner: int = -1
    ) -> None:
        self.c.append((cx, cy, r, z0, z1))
        self.cr.append(refl)
        self.co.append(owner)

    def sphere(  # noqa: PLR0917
        self, cx: float, cy: float, cz: float, r: float, refl: float, owner: int = -1
    ) -> None:
        self.s.append((cx, cy, cz, r))
        self.sr.append(refl)
        self.so.append(owner)

    def build(self) -> Primitives:
        def arr(v: list[tuple[float, ...]], k: int) -> F64:
            return np.asarray(v, np.float64).reshape(-1, k)

        return Primitives(
            arr(self.b, 7),
            np.asarray(self.br, np.float64),
            np.asarray(self.bo, np.int64),
            arr(self.c, 5),
            np.asarray(self.cr, np.float64),
            np.asarray(self.co, np.int64),
            arr(self.s, 4),
            np.asarray(self.sr, np.float64),
            np.asarray(self.so, np.int64),
        )


@dataclass(frozen=True)
class GroundMap:
    """Ground plane z = 0 with a material id per cell: material uint8[H, W] on `grid` ("map")."""

    grid: GridSpec
    material: NDArray[np.uint8]

    def lookup(self, xy: NDArray[np.floating]) -> NDArray[np.uint8]:
        """Uint8[N] material at world points xy [N, 2] (GRASS outside the map)."""
        idx, inside = self.grid.cell_of(np.asarray(xy, np.float64))
        out = np.full(len(idx), GRASS, np.uint8)
        out[inside] = self.material.reshape(-1)[idx[inside]]
        return out
