"""Procedural towns: a ring road with curved corners around a street grid, blocks and props."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw

from gevbev_core.data.synth.scene import (
    BUILDING,
    CROWN,
    FENCE,
    GRASS,
    LOT,
    PARKING,
    POLE,
    REFLECTIVITY,
    ROAD,
    SIDEWALK,
    TRUNK,
    WALL,
    GroundMap,
    PrimitiveBuilder,
    Primitives,
)
from gevbev_core.data.types import GridSpec

#: Resolution of the town's internal ground/material raster (m); the 0.2 m rasters sample it.
TOWN_RESOLUTION = 0.1
CURB_HEIGHT = 0.15


@dataclass(frozen=True)
class Street:
    """An axis-aligned street: centreline along `axis` (0: x, 1: y) at the other coordinate c.

    It spans [a, b] along its axis; `lanes` per direction of width lane_w; parking strips of
    width park_pos / park_neg on the side of +n / -n, n = left normal of the +axis direction
    ((0, 1) for axis 0, (-1, 0) for axis 1). Traffic drives on the right (REP-103 world).
    """

    index: int
    axis: int
    c: float
    a: float
    b: float
    lanes: int
    lane_w: float
    park_pos: float
    park_neg: float
    ring: bool
    speed_limit: float  # m/s

    @property
    def u(self) -> NDArray[np.float64]:
        return np.array([1.0, 0.0]) if self.axis == 0 else np.array([0.0, 1.0])

    @property
    def n(self) -> NDArray[np.float64]:
        return np.array([0.0, 1.0]) if self.axis == 0 else np.array([-1.0, 0.0])

    def half_width(self, side: int) -> float:
        """Half-width to the curb on the +n (side=+1) or -n (side=-1) side, parking included."""
        return self.lanes * self.lane_w + (self.park_pos if side > 0 else self.park_neg)

    def point(self, along: float, lateral: float) -> NDArray[np.float64]:
        """World xy of a point `along` the axis and `lateral` along +n."""
        p = np.zeros(2)
        p[self.axis] = along
        p[1 - self.axis] = self.c
        return p + lateral * self.n

    def lane_offset(self, direction: int, lane: int) -> float:
        """Offset along +n of the centre of lane `lane` (0 = curb lane) driving `direction`."""
        return -direction * (self.lanes - lane - 0.5) * self.lane_w


@dataclass(frozen=True)
class Node:
    """A junction of two streets at xy; `kind` is "x" (4-way) or "t" (T, `stem` ends there)."""

    index: int
    xy: tuple[float, float]
    streets: tuple[int, int]
    kind: str
    stem: int  # street index ending here, -1 for a 4-way
    phase_offset: float  # s, traffic-light cycle offset


@dataclass(frozen=True)
class ParkingSpot:
    """Where a parked vehicle may stand: centre xy, yaw and the largest length / width it fits."""

    x: float
    y: float
    yaw: float
    max_length: float
    max_width: float


@dataclass(frozen=True)
class Town:
    """A procedurally generated town (world frame "map", ground at z = 0).

    streets / nodes: the road network; ring corners: centres float64[4, 2] and radius of the
    ring road's curved corners; ground: material raster; static: buildings, walls, fences,
    poles, trees and curb slabs; spots: parking places along curbs and in parking lots.
    """

    seed: int
    streets: tuple[Street, ...]
    nodes: tuple[Node, ...]
    ring_half: tuple[float, float]
    ring_radius: float
    fillet: float
    ground: GroundMap
    static: Primitives
    spots: tuple[ParkingSpot, ...]
    signal_green: float
    signal_clear: float

    @property
    def cycle(self) -> float:
        return 2 * (self.signal_green + self.signal_clear)

    def green(self, node: int, axis: int, t: float) -> bool:
        """Whether traffic along `axis` has green at `node` at time t (s)."""
        ph = (t + self.nodes[node].phase_offset) % self.cycle
        start = 0.0 if axis == 0 else self.signal_green + self.signal_clear
        return start <= ph < start + self.signal_green

    def road_mask(self) -> NDArray[np.bool_]:
        """Bool[H, W] road surface (lanes, parking strips, junctions) on ground.grid."""
        return np.asarray(self.ground.material == ROAD)

    def is_road(self, xy: NDArray[np.floating]) -> NDArray[np.bool_]:
        """Bool[N] whether world points xy [N, 2] lie on the road surface."""
        return np.asarray(self.ground.lookup(xy) == ROAD)

    def road_raster_grid(self, resolution: float = 0.2) -> tuple[GridSpec, NDArray[np.bool_]]:
        """The road raster resampled to `resolution` (a multiple of TOWN_RESOLUTION), "map"."""
        g = self.ground.grid
        f = round(resolution / g.resolution)
        if f < 1 or abs(f * g.resolution - resolution) > 1e-9:
            raise ValueError(f"resolution {resolution} must be a multiple of {g.resolution}")
        h, w = g.height // f, g.width // f
        m = self.road_mask()[: h * f, : w * f].reshape(h, f, w, f).mean(axis=(1, 3)) >= 0.5
        return GridSpec(resolution, w, h, g.origin_x, g.origin_y), m


def _rounded_rect(
    x0: float, y0: float, x1: float, y1: float, radii: tuple[float, float, float, float]
) -> list[tuple[float, float]]:
    """Polygon of a rectangle with corner radii (x0y0, x1y0, x1y1, x0y1), counter-clockwise."""
    pts: list[tuple[float, float]] = []
    corners = ((x0, y0, math.pi), (x1, y0, 1.5 * math.pi), (x1, y1, 0.0), (x0, y1, 0.5 * math.pi))
    for (cx, cy, a0), r_want in zip(corners, radii, strict=True):
        r = max(0.0, min(r_want, (x1 - x0) / 2, (y1 - y0) / 2))
        sx = 1 if cx == x0 else -1
        sy = 1 if cy == y0 else -1
        ccx, ccy = cx + sx * r, cy + sy * r
        n = max(2, int(r * 2))
        for k in range(n + 1):
            a = a0 + 0.5 * math.pi * k / n
            pts.append((ccx + r * math.cos(a), ccy + r * math.sin(a)))
    return pts


class _Painter:
    """Draws material polygons on the town raster (world metres -> pixel centres)."""

    def __init__(self, grid: GridSpec) -> None:
        self.g = grid
        self.img = Image.new("L", (grid.width, grid.height), GRASS)
        self.draw = ImageDraw.Draw(self.img)

    def poly(self, pts: list[tuple[float, float]], material: int) -> None:
        g = self.g
        px = [
            ((x - g.origin_x) / g.resolution - 0.5, (y - g.origin_y) / g.resolution - 0.5)
            for x, y in pts
        ]
        self.draw.polygon(px, fill=material)

    def rect(self, x0: float, y0: float, x1: float, y1: float, material: int) -> None:
        self.poly([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], material)

    def material(self) -> NDArray[np.uint8]:
        return np.asarray(self.img, np.uint8).copy()


def _street_positions(rng: np.random.Generator, lo: float, hi: float) -> list[float]:
    out: list[float] = []
    x = lo + rng.uniform(0, 20)
    while x < hi:
        out.append(x)
        x += rng.uniform(60, 100)
    return out


def make_town(seed: int) -> Town:
    """Build a town deterministically from `seed` (about 0.3-1 s)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x70E2]))
    hx, hy = rng.uniform(110, 165), rng.uniform(110, 165)
    rc = rng.uniform(26, 40)
    fillet = rng.uniform(6, 9)
    walk = rng.uniform(2.0, 3.5)
    lane_pick = [int(rng.choice([1, 2, 3], p=[0.35, 0.45, 0.2])) for _ in range(16)]
    # The ring carries at least as many lanes as any street so right turns never merge lanes.
    ring_lanes = max(2, *lane_pick)
    ring_lw = 3.5
    hw_ring = ring_lanes * ring_lw
    margin = 45.0
    streets: list[Street] = []
    ring_speed = rng.uniform(12.5, 15.5)
    # Ring sides: bottom, right, top, left (axis-aligned straight parts between the corners).
    for axis, c in ((0, -hy), (1, hx), (0, hy), (1, -hx)):
        span = (hx - rc) if axis == 0 else (hy - rc)
        streets.append(
            Street(len(streets), axis, c, -span, span, ring_lanes, ring_lw, 0, 0, True, ring_speed)
        )
    interior: dict[int, list[int]] = {0: [], 1: []}
    li = 0
    for axis in (1, 0):  # vertical streets (along y) at x positions, then horizontal ones
        half = hx if axis == 1 else hy
        other_half = hy if axis == 1 else hx
        lo, hi = -half + rc + 22, half - rc - 22
        for pos in _street_positions(rng, lo, hi):
            lanes = lane_pick[li % len(lane_pick)]
            li += 1
            lw = rng.uniform(3.2, 3.6)
            pp = 2.4 if rng.random() < 0.35 else 0.0
            pn = 2.4 if rng.random() < 0.35 else 0.0
            streets.append(
                Street(
                    len(streets),
                    axis,
                    pos,
                    -other_half,
                    other_half,
                    lanes,
                    lw,
                    pp,
                    pn,
                    False,
                    rng.uniform(8.5, 13.5),
                )
            )
            interior[axis].append(len(streets) - 1)
    green, clear = rng.uniform(10, 16), 3.5
    nodes: list[Node] = []

    def add_node(xy: tuple[float, float], s1: int, s2: int, kind: str, stem: int) -> None:
        off = float(rng.uniform(0, 2 * (green + clear)))
        nodes.append(Node(len(nodes), xy, (s1, s2), kind, stem, off))

    for v in interior[1]:
        for h in interior[0]:
            add_node((streets[v].c, streets[h].c), v, h, "x", -1)
        add_node((streets[v].c, -hy), v, 0, "t", v)
        add_node((streets[v].c, hy), v, 2, "t", v)
    for h in interior[0]:
        add_node((hx, streets[h].c), h, 1, "t", h)
        add_node((-hx, streets[h].c), h, 3, "t", h)

    ext = max(hx, hy) + hw_ring + walk + margin
    grid = GridSpec.centered(round(ext / 10) * 10.0, TOWN_RESOLUTION)
    paint = _Painter(grid)
    pb = PrimitiveBuilder()
    spots: list[ParkingSpot] = []
    # Outer sidewalk ring, then the road out to the ring's outer edge; blocks go on top.
    ro = rc + hw_ring
    ox, oy = hx + hw_ring, hy + hw_ring
    paint.poly(_rounded_rect(-ox - walk, -oy - walk, ox + walk, oy + walk, (ro + walk,) * 4),
               SIDEWALK)  # fmt: skip
    paint.poly(_rounded_rect(-ox, -oy, ox, oy, (ro,) * 4), ROAD)
    _curb_loop(pb, -ox, -oy, ox, oy, (ro,) * 4, walk, outer=True)
    # Blocks inside the ring: intervals between street edges along x and y.
    xs = [(-hx + hw_ring, True)]
    for v in interior[1]:
        s = streets[v]
        xs += [(s.c - s.half_width(+1), False), (s.c + s.half_width(-1), False)]
    xs.append((hx - hw_ring, True))
    ys = [(-hy + hw_ring, True)]
    for h in interior[0]:
        s = streets[h]
        ys += [(s.c - s.half_width(-1), False), (s.c + s.half_width(+1), False)]
    ys.append((hy - hw_ring, True))
    ri = rc - hw_ring
    for i in range(0, len(xs), 2):
        for j in range(0, len(ys), 2):
            (x0, rx0), (x1, rx1) = xs[i], xs[i + 1]
            (y0, ry0), (y1, ry1) = ys[j], ys[j + 1]
            radii = (
                ri if rx0 and ry0 else fillet,
                ri if rx1 and ry0 else fillet,
                ri if rx1 and ry1 else fillet,
                ri if rx0 and ry1 else fillet,
            )
            _block(rng, paint, pb, spots, (x0, y0, x1, y1), radii, walk)
    _outskirts(rng, paint, pb, hx + hw_ring + walk, hy + hw_ring + walk, ro + walk, ext)
    _street_furniture(rng, pb, spots, streets, nodes, walk, fillet)
    return Town(
        seed=seed,
        streets=tuple(streets),
        nodes=tuple(nodes),
        ring_half=(hx, hy),
        ring_radius=rc,
        fillet=fillet,
        ground=GroundMap(grid, paint.material()),
        static=pb.build(),
        spots=tuple(spots),
        signal_green=green,
        signal_clear=clear,
    )


def _curb_loop(  # noqa: PLR0917
    pb: PrimitiveBuilder,
    x0: float,
    y0: float,
    x1: float,
    y1: float,
    radii: tuple[float, float, float, float],
    walk: float,
    *,
    outer: bool = False,
) -> None:
    """Raised sidewalk slabs (CURB_HEIGHT) along the loop (x0, y0, x1, y1), <= 10 m pieces.

    For a block the slab lies inside the rectangle; for the outer ring (outer=True) outside.
    """
    refl = float(REFLECTIVITY[SIDEWALK])
    sgn = -1.0 if outer else 1.0
    for (ax, ay), (bx, by), r0, r1 in (
        ((x0, y0), (x1, y0), radii[0], radii[1]),
        ((x1, y0), (x1, y1), radii[1], radii[2]),
        ((x1, y1), (x0, y1), radii[2], radii[3]),
        ((x0, y1), (x0, y0), radii[3], radii[0]),
    ):
        length = math.hypot(bx - ax, by - ay)
        ux, uy = (bx - ax) / length, (by - ay) / length
        nx, ny = -uy * sgn, ux * sgn  # towards the slab's side
        run = length - r0 - r1
        if run <= 0.5:
            continue
        k = max(1, math.ceil(run / 10.0))
        for m in range(k):
            mid = r0 + (m + 0.5) * run / k
            cx = ax + ux * mid + nx * walk / 2
            cy = ay + uy * mid + ny * walk / 2
            pb.box(cx, cy, 0.0, run / k, walk, CURB_HEIGHT, math.atan2(uy, ux), refl)
    corners = ((x0, y0, 1, 1), (x1, y0, -1, 1), (x1, y1, -1, -1), (x0, y1, 1, -1))
    for (cx, cy, sx, sy), r in zip(corners, radii, strict=True):
        # Quarter-circle slab approximated by short tangent boxes along the arc.
        ccx, ccy = cx + sx * r, cy + sy * r
        rm = r - sgn * walk / 2
        if rm <= 0.3:
            continue
        a_mid = math.atan2(-sy, -sx)
        n = max(2, math.ceil(0.5 * math.pi * rm / 4.0))
        for k in range(n):
            a = a_mid + math.pi * (0.5 * (k + 0.5) / n - 0.25)
            length = 0.5 * math.pi * rm / n + 0.2
            pb.box(ccx + rm * math.cos(a), ccy + rm * math.sin(a), 0.0, length, walk,
                   CURB_HEIGHT, a + 0.5 * math.pi, refl)  # fmt: skip


def _tree(rng: np.random.Generator, pb: PrimitiveBuilder, x: float, y: float, big: bool) -> None:
    trunk_h = rng.uniform(2.2, 3.5) if big else rng.uniform(2.6, 3.4)
    crown = rng.uniform(1.8, 3.2) if big else rng.uniform(1.2, 2.0)
    # Street-tree crowns overhang the road: keep them above the tallest vehicles (3.4 m).
    cz = trunk_h + crown * 0.8 if big else max(trunk_h + crown * 0.8, 3.5 + crown)
    pb.cylinder(x, y, rng.uniform(0.15, 0.3), 0.0, cz - crown * 0.3, REFLECTIVITY[TRUNK])
    pb.sphere(x, y, cz, crown, REFLECTIVITY[CROWN] * rng.uniform(0.85, 1.15))


def _fence(
    pb: PrimitiveBuilder, a: tuple[float, float], b: tuple[float, float], kind: int, h: float
) -> None:
    length = math.hypot(b[0] - a[0], b[1] - a[1])
    if length < 0.5:
        return
    k = max(1, math.ceil(length / 10.0))
    yaw = math.atan2(b[1] - a[1], b[0] - a[0])
    thick = 0.08 if kind == FENCE else 0.3
    for m in range(k):
        t = (m + 0.5) / k
        pb.box(a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), 0.0, length / k, thick, h,
               yaw, REFLECTIVITY[kind])  # fmt: skip


def _block(  # noqa: PLR0917
    rng: np.random.Generator,
    paint: _Painter,
    pb: PrimitiveBuilder,
    spots: list[ParkingSpot],
    rect: tuple[float, float, float, float],
    radii: tuple[float, float, float, float],
    walk: float,
) -> None:
    """One city block: sidewalk border with curb, then buildings, a park or a parking lot."""
    x0, y0, x1, y1 = rect
    paint.poly(_rounded_rect(x0, y0, x1, y1, radii), SIDEWALK)
    _curb_loop(pb, x0, y0, x1, y1, radii, walk)
    ix0, iy0, ix1, iy1 = x0 + walk, y0 + walk, x1 - walk, y1 - walk
    r0, r1, r2, r3 = (max(0.0, r - walk) for r in radii)
    inner = (r0, r1, r2, r3)
    kind = rng.choice(["buildings", "park", "parking"], p=[0.55, 0.22, 0.23])
    if kind == "parking":
        paint.poly(_rounded_rect(ix0, iy0, ix1, iy1, inner), PARKING)
        _parking_lot(rng, pb, spots, (ix0 + 3, iy0 + 3, ix1 - 3, iy1 - 3))
        _fence(pb, (ix0 + 1, iy1 - 1), (ix1 - 1, iy1 - 1), WALL, rng.uniform(1.0, 2.5))
        return
    paint.poly(_rounded_rect(ix0, iy0, ix1, iy1, inner), GRASS)
    if kind == "park":
        n = int((ix1 - ix0) * (iy1 - iy0) / rng.uniform(120, 300))
        for _ in range(n):
            _tree(rng, pb, rng.uniform(ix0 + 4, ix1 - 4), rng.uniform(iy0 + 4, iy1 - 4), True)
        if rng.random() < 0.6:
            e = 1.0
            corners = [(ix0 + e, iy0 + e), (ix1 - e, iy0 + e), (ix1 - e, iy1 - e),
                       (ix0 + e, iy1 - e)]  # fmt: skip
            for k in range(4):
                if rng.random() < 0.75:
                    _fence(pb, corners[k], corners[(k + 1) % 4], FENCE, rng.uniform(1.0, 1.8))
        return
    # Buildings: split the block along its long side into lots, each with a set-back building.
    long_x = (ix1 - ix0) >= (iy1 - iy0)
    span0, span1 = (ix0, ix1) if long_x else (iy0, iy1)
    cuts = [span0]
    while cuts[-1] < span1 - 18:
        cuts.append(min(span1, cuts[-1] + rng.uniform(18, 45)))
    cuts[-1] = span1
    for a, b in itertools.pairwise(cuts):
        if b - a < 8:
            continue
        sb = rng.uniform(0.5, 4.0)
        if long_x:
            bx0, bx1, by0, by1 = a + 1.5, b - 1.5, iy0 + sb, iy1 - sb
        else:
            bx0, bx1, by0, by1 = ix0 + sb, ix1 - sb, a + 1.5, b - 1.5
        # Keep clear of the rounded block corners.
        cut = max(radii) - walk
        bx0, by0 = max(bx0, ix0 + cut * 0.4), max(by0, iy0 + cut * 0.4)
        bx1, by1 = min(bx1, ix1 - cut * 0.4), min(by1, iy1 - cut * 0.4)
        if bx1 - bx0 < 6 or by1 - by0 < 6:
            continue
        h = float(rng.choice([rng.uniform(5, 12), rng.uniform(12, 40)], p=[0.6, 0.4]))
        paint.rect(bx0, by0, bx1, by1, LOT)
        pb.box((bx0 + bx1) / 2, (by0 + by1) / 2, 0.0, bx1 - bx0, by1 - by0, h, 0.0,
               REFLECTIVITY[BUILDING] * rng.uniform(0.7, 1.3))  # fmt: skip
    if rng.random() < 0.4:
        _fence(pb, (ix0 + 0.5, iy0 + 0.5), (ix0 + 0.5, iy1 - 0.5), WALL, rng.uniform(1.5, 3.0))


def _parking_lot(
    rng: np.random.Generator,
    pb: PrimitiveBuilder,
    spots: list[ParkingSpot],
    rect: tuple[float, float, float, float],
) -> None:
    """Rows of perpendicular stalls (2.7 m x 5.5 m) with 7 m aisles, and a few lamp poles."""
    x0, y0, x1, y1 = rect
    long_x = (x1 - x0) >= (y1 - y0)
    a0, a1, b0, b1 = (x0, x1, y0, y1) if long_x else (y0, y1, x0, x1)
    row, i = b0, 0
    yaw = 0.5 * math.pi if long_x else 0.0
    while row + 5.5 <= b1:
        for m in range(int((a1 - a0) // 2.7)):
            a, c = a0 + (m + 0.5) * 2.7, row + 2.75
            x, y = (a, c) if long_x else (c, a)
            flip = math.pi if rng.random() < 0.5 else 0.0
            spots.append(ParkingSpot(x, y, yaw + flip, 5.3, 2.2))
        row += 5.5 + (7.0 if i % 2 else 0.0)  # back-to-back rows, then an aisle
        i += 1
    for _ in range(int((x1 - x0) * (y1 - y0) / 900)):
        pb.cylinder(rng.uniform(x0, x1), rng.uniform(y0, y1), 0.12, 0.0, 6.0, REFLECTIVITY[POLE])


def _outskirts(  # noqa: PLR0917
    rng: np.random.Generator,
    paint: _Painter,
    pb: PrimitiveBuilder,
    ox: float,
    oy: float,
    r_out: float,
    ext: float,
) -> None:
    """Beyond the ring's outer sidewalk: buildings and trees on grass."""
    for side in range(4):
        along_half = (ox if side % 2 == 0 else oy) - r_out
        t = -along_half
        while t < along_half - 10:
            w = rng.uniform(15, 40)
            depth = rng.uniform(10, 25)
            sb = rng.uniform(3, 10)
            if rng.random() < 0.65 and t + w < along_half:
                c_along = t + w / 2
                c_out = (oy if side % 2 == 0 else ox) + sb + depth / 2
                h = rng.uniform(5, 25)
                if side == 0:
                    cx, cy, lx, ly = c_along, -c_out, w, depth
                elif side == 1:
                    cx, cy, lx, ly = c_out, c_along, depth, w
                elif side == 2:
                    cx, cy, lx, ly = -c_along, c_out, w, depth
                else:
                    cx, cy, lx, ly = -c_out, -c_along, depth, w
                if max(abs(cx) + lx / 2, abs(cy) + ly / 2) < ext - 1:
                    paint.rect(cx - lx / 2, cy - ly / 2, cx + lx / 2, cy + ly / 2, LOT)
                    pb.box(cx, cy, 0.0, lx, ly, h, 0.0,
                           REFLECTIVITY[BUILDING] * rng.uniform(0.7, 1.3))  # fmt: skip
            else:
                for _ in range(int(rng.integers(1, 4))):
                    a = t + rng.uniform(0, w)
                    o = (oy if side % 2 == 0 else ox) + rng.uniform(3, 12)
                    pos = [(a, -o), (o, a), (-a, o), (-o, -a)][side]
                    _tree(rng, pb, pos[0], pos[1], True)
            t += w + rng.uniform(2, 12)


def _street_furniture(  # noqa: PLR0917
    rng: np.random.Generator,
    pb: PrimitiveBuilder,
    spots: list[ParkingSpot],
    streets: list[Street],
    nodes: list[Node],
    walk: float,
    fillet: float,
) -> None:
    """Lamp poles and trees on the sidewalks, parking spots in the parking strips."""
    for s in streets:
        crossings = sorted(
            nodes[k].xy[s.axis] for k in range(len(nodes)) if s.index in nodes[k].streets
        )
        ends = [s.a, *crossings, s.b]
        for side in (+1, -1):
            hw = s.half_width(side)
            trees = rng.random() < 0.5
            pole_step = rng.uniform(25, 35)
            park = (s.park_pos if side > 0 else s.park_neg) > 0
            for lo, hi in itertools.pairwise(ends):
                keep = 12.0 + fillet + (0 if s.ring else 6)
                a, b = lo + keep, hi - keep
                if b - a < 5:
                    continue
                t = a + rng.uniform(0, pole_step)
                while t < b:
                    p = s.point(t, side * (hw + 0.5))
                    pb.cylinder(p[0], p[1], 0.12, 0.0, rng.uniform(6.5, 8.0), REFLECTIVITY[POLE])
                    t += pole_step
                if trees:
                    t = a + rng.uniform(3, 8)
                    while t < b:
                        p = s.point(t, side * (hw + walk * 0.6))
                        _tree(rng, pb, float(p[0]), float(p[1]), False)
                        t += rng.uniform(8, 15)
                if park:
                    t = a + rng.uniform(0, 3)
                    yaw = math.atan2(s.u[1], s.u[0]) + (0.0 if side < 0 else math.pi)
                    while t + 6.5 < b:
                        p = s.point(t + 3.25, side * (hw - 1.2))
                        spots.append(ParkingSpot(float(p[0]), float(p[1]), yaw, 5.6, 2.1))
                        t += 6.5
