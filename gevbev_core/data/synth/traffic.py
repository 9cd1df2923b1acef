"""Vehicles over time: lane routes, traffic lights, IDM car following, parked cars, CAV choice."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gevbev_core.data.synth.scene import Primitives
from gevbev_core.data.synth.town import Town
from gevbev_core.data.types import F64, LABEL_BUS, LABEL_CAR, LABEL_TRUCK, LABEL_VAN
from gevbev_core.errors import ConfigError

DS = 0.25  # route sampling step (m)
DT = 0.05  # simulation tick (s): CARLA's 20 Hz; frames are recorded every other tick (10 Hz)
WARMUP_TICKS = 100  # 5 s for the spawned traffic to settle into car following
LOOK_STEP, LOOK_N = 0.6, 100  # corridor look-ahead: 60 m in 0.6 m steps

# Class: (probability for driving traffic, length, width, height ranges in m).
CLASSES = {
    LABEL_CAR: (0.74, (4.0, 5.0), (1.78, 2.0), (1.4, 1.65)),
    LABEL_VAN: (0.13, (4.9, 5.6), (1.95, 2.1), (1.9, 2.3)),
    LABEL_TRUCK: (0.07, (8.0, 10.0), (2.45, 2.55), (3.0, 3.4)),
    LABEL_BUS: (0.06, (11.5, 12.5), (2.5, 2.55), (3.0, 3.3)),
}


@dataclass(frozen=True)
class Route:
    """A lane path sampled every DS metres: xy float64[P, 2], heading [P] (rad), vmax [P] (m/s).

    stops float64[E, 3]: (s of the stop line, node index, axis of approach) in route order.
    """

    xy: F64
    heading: F64
    vmax: F64
    stops: F64


@dataclass(frozen=True)
class Traffic:
    """All vehicles of a scenario over its recorded frames (world frame "map").

    ids int64[V] (CARLA-like actor ids), labels uint8[V], sizes float64[V, 3] (l, w, h),
    states float64[T, V, 4] (x, y, yaw, speed m/s) at the T recorded frames (10 Hz),
    driving bool[V], cavs: vehicle indices of the CAVs (ego first, smallest id),
    comm_range: the range (m) all CAVs keep to the ego over the scenario.
    """

    ids: NDArray[np.int64]
    labels: NDArray[np.uint8]
    sizes: F64
    states: F64
    driving: NDArray[np.bool_]
    cavs: tuple[int, ...]
    comm_range: float


def _rot90(v: NDArray[np.float64], left: bool) -> NDArray[np.float64]:
    return np.array([-v[1], v[0]]) if left else np.array([v[1], -v[0]])


def _line(p0: NDArray[np.float64], p1: NDArray[np.float64]) -> F64:
    n = max(2, math.ceil(float(np.linalg.norm(p1 - p0)) / DS) + 1)
    return np.asarray(p0 + np.linspace(0, 1, n)[:, None] * (p1 - p0), np.float64)


def _arc(c: NDArray[np.float64], r: float, a0: float, sweep: float) -> F64:
    n = max(3, math.ceil(abs(sweep) * r / DS) + 1)
    a = a0 + np.linspace(0, sweep, n)
    return np.stack([c[0] + r * np.cos(a), c[1] + r * np.sin(a)], axis=1)


def build_route(  # noqa: PLR0917
    town: Town,
    rng: np.random.Generator,
    street: int,
    direction: int,
    lane: int,
    along: float,
    length: float,
) -> Route:
    """Random lane walk of at least `length` m: straight on, or right turns (curb lane only).

    Left turns are never taken, so at a signalised junction no two green movements cross.
    """
    nodes_on: dict[int, list[tuple[float, int]]] = {s.index: [] for s in town.streets}
    for nd in town.nodes:
        for si in nd.streets:
            nodes_on[si].append((nd.xy[town.streets[si].axis], nd.index))
    pieces: list[F64] = []
    limits: list[float] = []
    stops: list[tuple[float, int, int]] = []
    s_done = 0.0
    s_cur, d, k, t = town.streets[street], direction, lane, along
    while s_done < length:
        lat = s_cur.lane_offset(d, k)
        h = d * s_cur.u
        ahead = sorted(
            ((tn, ni) for tn, ni in nodes_on[s_cur.index] if d * (tn - t) > 0.5),
            key=lambda x: d * x[0],
        )
        p0 = s_cur.point(t, lat)
        if not ahead:  # a ring side's end: follow the curved corner to the next side
            t_end = s_cur.b if d > 0 else s_cur.a
            p1 = s_cur.point(t_end, lat)
            inward = np.zeros(2)
            inward[1 - s_cur.axis] = -np.sign(s_cur.c)
            q = s_cur.point(t_end, 0.0) + town.ring_radius * inward
            left = float(h[0] * (q - p1)[1] - h[1] * (q - p1)[0]) > 0
            r = float(np.linalg.norm(p1 - q))
            a0 = math.atan2(p1[1] - q[1], p1[0] - q[0])
            arc = _arc(q, r, a0, 0.5 * math.pi if left else -0.5 * math.pi)
            pieces += [_line(p0, p1), arc]
            limits += [s_cur.speed_limit, min(s_cur.speed_limit, math.sqrt(2.5 * r))]
            s_done += float(np.linalg.norm(p1 - p0)) + 0.5 * math.pi * r
            h2 = _rot90(h, left)
            s_cur = next(
                s
                for s in town.streets
                if s.ring and s.axis != s_cur.axis and np.sign(s.c) == np.sign(arc[-1][1 - s.axis])
            )
            d = round(float(h2 @ s_cur.u))
            t = float(arc[-1][s_cur.axis])
            continue
        tn, ni = ahead[0]
        node = town.nodes[ni]
        o_st = town.streets[node.streets[0] if node.streets[1] == s_cur.index else node.streets[1]]
        hw_c = max(o_st.half_width(1), o_st.half_width(-1))
        rvec = _rot90(h, False)
        d2 = round(float(rvec @ o_st.u))
        t_o = node.xy[o_st.axis]
        right_ok = (d2 > 0 and t_o < o_st.b - 1) or (d2 < 0 and t_o > o_st.a + 1)
        stem_end = node.stem == s_cur.index
        turn = stem_end or (right_ok and k == 0 and rng.random() < 0.3)
        if not turn:
            p1 = s_cur.point(tn - d * (hw_c + 1.0), lat)
            p2 = s_cur.point(tn + d * (hw_c + 1.0), lat)
            seg0 = float(np.linalg.norm(p1 - p0))
            stops.append((s_done + seg0, ni, s_cur.axis))
            pieces += [_line(p0, p1), _line(p1, p2)]
            limits += [s_cur.speed_limit, s_cur.speed_limit]
            s_done += seg0 + 2 * (hw_c + 1.0)
            t = tn + d * (hw_c + 1.0)
            continue
        k2 = min(k, o_st.lanes - 1)
        o_in = (s_cur.lanes - k - 0.5) * s_cur.lane_w
        o_out = (o_st.lanes - k2 - 0.5) * o_st.lane_w
        q_in = s_cur.half_width(-d) - o_in
        side_out = 1 if float(-h @ o_st.n) > 0 else -1
        q_out = o_st.half_width(side_out) - o_out
        r = town.fillet + min(q_in, q_out)
        nxy = np.asarray(node.xy, np.float64)
        c = nxy + (o_in + r) * rvec - (o_out + r) * h
        a_start = c - r * rvec
        a0 = math.atan2(-rvec[1], -rvec[0])
        arc = _arc(c, r, a0, -0.5 * math.pi)
        seg0 = float(np.linalg.norm(a_start - p0))
        stops.append((s_done + seg0 + (o_out + r) - (hw_c + 1.0), ni, s_cur.axis))
        pieces += [_line(p0, a_start), arc]
        limits += [s_cur.speed_limit, min(s_cur.speed_limit, math.sqrt(2.5 * r))]
        s_done += seg0 + 0.5 * math.pi * r
        s_cur, d, k = o_st, d2, k2
        t = float(arc[-1][s_cur.axis])
    xy = np.concatenate(pieces)
    lim = np.concatenate([np.full(len(p), v) for p, v in zip(pieces, limits, strict=True)])
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    keep = np.concatenate([[True], step > 1e-6])
    xy, lim = xy[keep], lim[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    su = np.arange(0.0, s[-1], DS)
    x = np.interp(su, s, xy[:, 0])
    y = np.interp(su, s, xy[:, 1])
    idx = np.clip(np.searchsorted(s, su), 0, len(s) - 1)
    vmax = np.minimum(lim[idx], lim[np.maximum(idx - 1, 0)])
    g = np.stack([np.gradient(x), np.gradient(y)], axis=1)
    head = np.arctan2(g[:, 1], g[:, 0])
    stop_arr = np.asarray(stops, np.float64).reshape(-1, 3)
    return Route(np.stack([x, y], axis=1), head, vmax, stop_arr)


def bev_corners(b: F64) -> F64:
    """Float64[N, 4, 2] corners of BEV boxes b [N, 5] = (x, y, l, w, yaw)."""
    c, s = np.cos(b[:, 4]), np.sin(b[:, 4])
    lx = np.array([1, 1, -1, -1]) * 0.5
    ly = np.array([1, -1, -1, 1]) * 0.5
    dx = lx[None] * b[:, 2:3]
    dy = ly[None] * b[:, 3:4]
    return np.stack(
        [
            b[:, :1] + c[:, None] * dx - s[:, None] * dy,
            b[:, 1:2] + s[:, None] * dx + c[:, None] * dy,
        ],
        axis=2,
    )


def bev_overlap(a: F64, b: F64) -> NDArray[np.bool_]:
    """Bool[N]: whether BEV boxes a[i] and b[i] ([N, 5] x, y, l, w, yaw) overlap (SAT)."""
    ca, cb = bev_corners(a), bev_corners(b)
    sep = np.zeros(len(a), bool)
    for yaw in (a[:, 4], b[:, 4]):
        for ax in (
            np.stack([np.cos(yaw), np.sin(yaw)], 1),
            np.stack([-np.sin(yaw), np.cos(yaw)], 1),
        ):
            pa = np.einsum("nkd,nd->nk", ca, ax)
            pb = np.einsum("nkd,nd->nk", cb, ax)
            sep |= (pa.max(1) < pb.min(1)) | (pb.max(1) < pa.min(1))
    return ~sep


def any_overlap(boxes: F64, movers: int | None = None) -> bool:
    """Whether any two of the BEV boxes [N, 5] overlap; with movers, only pairs involving
    one of the first `movers` boxes are tested."""
    i, j = np.triu_indices(len(boxes), 1)
    if movers is not None:
        keep = i < movers
        i, j = i[keep], j[keep]
    near = np.hypot(*(boxes[i, :2] - boxes[j, :2]).T) < 0.5 * (
        np.hypot(boxes[i, 2], boxes[i, 3]) + np.hypot(boxes[j, 2], boxes[j, 3])
    )
    i, j = i[near], j[near]
    return bool(bev_overlap(boxes[i], boxes[j]).any()) if len(i) else False


def _sample_size(rng: np.random.Generator, label: int) -> tuple[float, float, float]:
    _, lr, wr, hr = CLASSES[label]
    return (float(rng.uniform(*lr)), float(rng.uniform(*wr)), float(rng.uniform(*hr)))


def _spawn_slots(
    town: Town, rng: np.random.Generator, n: int
) -> list[tuple[int, int, int, float]]:
    """(street, direction, lane, along) spawn places on straight lane parts, not in junctions."""
    weights = np.array([(s.b - s.a) * s.lanes for s in town.streets])
    out = []
    hw_ring = town.streets[0].half_width(1)
    for _ in range(n * 4):
        si = int(rng.choice(len(town.streets), p=weights / weights.sum()))
        s = town.streets[si]
        lo, hi = s.a + (0 if s.ring else hw_ring + 8), s.b - (0 if s.ring else hw_ring + 8)
        t = float(rng.uniform(lo, hi))
        clear = True
        for nd in town.nodes:
            if si in nd.streets:
                o = town.streets[nd.streets[0] if nd.streets[1] == si else nd.streets[1]]
                if abs(nd.xy[s.axis] - t) < max(o.half_width(1), o.half_width(-1)) + 8:
                    clear = False
        if clear:
            out.append((si, int(rng.choice([-1, 1])), int(rng.integers(0, s.lanes)), t))
        if len(out) == n:
            break
    return out


def simulate(
    town: Town, seed: int, frames: int, cavs: int, *, density: float = 1 / 45.0
) -> Traffic:
    """Spawn and simulate traffic for `frames` 10 Hz frames and choose `cavs` CAVs.

    Retries with new spawns until no two vehicles overlap in any frame and `cavs` driving cars
    stay within a communication range (45-70 m) of the ego throughout.
    """
    if not 1 <= cavs <= 8:
        raise ConfigError(f"cavs must be in 1..8, got {cavs}")
    for attempt in range(12):
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x7AF1, attempt]))
        res = _simulate_once(town, rng, frames, cavs, density)
        if res is not None:
            return res
    raise ConfigError(
        f"synthetic traffic: no collision-free scenario with {cavs} CAVs in range after 12 "
        f"tries (seed {seed}); try another seed or fewer CAVs"
    )


def corridor_gaps(  # noqa: PLR0917
    pts: F64, pos: F64, yaw: F64, v: F64, hl: F64, hw: F64, look: F64, *, cull: bool = True
) -> tuple[F64, F64]:
    """Car following: for each vehicle i, the look-ahead distance of the first of its corridor
    points pts[i] (float64[N, M, 2], the centreline ahead of its bumper at distances
    look[M]) inside another vehicle's box grown by i's half width + 0.3 m, and that vehicle's
    speed along i's heading. pos [N, 2], yaw [N], v [N], hl / hw [N] half length / width.
    Returns gap float64[N] (inf: nothing ahead) and lead speed float64[N] (0 there).

    cull: skip, exactly, the vehicles whose centre is out of reach of the bounding box of i's
    corridor (False: test every pair within range, the slow reference).
    """
    n = len(pos)
    gap, v_lead = np.full(n, np.inf), np.zeros(n)
    dist = np.hypot(pos[:, None, 0] - pos[None, :, 0], pos[:, None, 1] - pos[None, :, 1])
    near = (dist < LOOK_N * LOOK_STEP + hl[None] + 5) & ~np.eye(n, dtype=bool)
    if cull:  # j's box reaches at most its half diagonal, grown by i's margin, from its centre
        lo, hi = pts.min(axis=1), pts.max(axis=1)  # [N, 2]
        reach = np.hypot(hl[None] + hw[:, None] + 0.3, hw[None] + hw[:, None] + 0.3)
        for k in range(2):
            near &= pos[None, :, k] >= lo[:, None, k] - reach
            near &= pos[None, :, k] <= hi[:, None, k] + reach
    ii, jj = np.nonzero(near)
    if len(ii):
        c, sn = np.cos(yaw[jj]), np.sin(yaw[jj])
        rel = pts[ii] - pos[jj][:, None]
        lx = rel[..., 0] * c[:, None] + rel[..., 1] * sn[:, None]
        ly = -rel[..., 0] * sn[:, None] + rel[..., 1] * c[:, None]
        mw = (hw[ii] + 0.3)[:, None]
        inside = (np.abs(lx) < hl[jj][:, None] + mw) & (np.abs(ly) < hw[jj][:, None] + mw)
        hit = inside.any(axis=1)
        first = np.argmax(inside, axis=1)
        g = np.where(hit, look[first], np.inf)
        order = np.lexsort((g, ii))
        ii, jj, g = ii[order], jj[order], g[order]
        firsts = np.unique(ii, return_index=True)[1]
        ii, jj, g = ii[firsts], jj[firsts], g[firsts]
        gap[ii] = g
        lead = np.maximum(0.0, v[jj] * np.cos(yaw[jj] - yaw[ii]))
        v_lead[ii] = np.where(np.isfinite(g), lead, 0.0)
    return gap, v_lead


def _simulate_once(
    town: Town, rng: np.random.Generator, frames: int, cavs: int, density: float
) -> Traffic | None:
    total_len = sum((s.b - s.a) * s.lanes * 2 for s in town.streets)
    n_drive = int(total_len * density)
    labels_l: list[int] = []
    sizes_l: list[tuple[float, float, float]] = []
    routes: list[Route] = []
    ticks = WARMUP_TICKS + 2 * frames
    probs = np.array([CLASSES[c][0] for c in CLASSES])
    placed: list[tuple[float, float, float, float, float]] = []
    for si, d, k, t in _spawn_slots(town, rng, n_drive):
        lab = int(rng.choice(list(CLASSES), p=probs / probs.sum()))
        size = _sample_size(rng, lab)
        vmax = town.streets[si].speed_limit * 1.1
        route = build_route(town, rng, si, d, k, t, vmax * ticks * DT + LOOK_STEP * LOOK_N + 40)
        p, yaw = route.xy[0], route.heading[0]
        cand = (p[0], p[1], size[0] + 3.0, size[1], yaw)
        if placed and bev_overlap(np.array([cand] * len(placed)), np.array(placed)).any():
            continue
        placed.append(cand)
        labels_l.append(lab)
        sizes_l.append(size)
        routes.append(route)
    nd = len(routes)
    # Parked vehicles in a random share of the parking spots.
    park_rows: list[tuple[float, float, float, float]] = []
    fill = rng.uniform(0.4, 0.85)
    for sp in town.spots:
        if rng.random() > fill:
            continue
        lab = LABEL_CAR if rng.random() < 0.85 else LABEL_VAN
        size = _sample_size(rng, lab)
        if size[0] > sp.max_length or size[1] > sp.max_width:
            size = (min(size[0], sp.max_length - 0.2), min(size[1], sp.max_width - 0.1), size[2])
        yaw = sp.yaw + rng.normal(0, 0.02)
        park_rows.append((sp.x + rng.normal(0, 0.1), sp.y + rng.normal(0, 0.05), yaw, 0.0))
        labels_l.append(lab)
        sizes_l.append(size)
    sizes = np.asarray(sizes_l, np.float64).reshape(-1, 3)
    labels = np.asarray(labels_l, np.uint8)
    nv = len(labels)
    if nd < cavs:
        return None
    pmax = max(len(r.xy) for r in routes)
    rxy = np.zeros((nd, pmax, 2))
    rhd = np.zeros((nd, pmax))
    rvm = np.zeros((nd, pmax))
    emax = max(1, *(len(r.stops) for r in routes))
    stops = np.zeros((nd, emax, 3))
    stops[:, :, 0] = np.inf  # padding: a stop line never reached
    for i, r in enumerate(routes):
        m = len(r.xy)
        rxy[i, :m], rhd[i, :m], rvm[i, :m] = r.xy, r.heading, r.vmax
        rxy[i, m:], rhd[i, m:], rvm[i, m:] = r.xy[-1], r.heading[-1], r.vmax[-1]
        stops[i, : len(r.stops)] = r.stops
    lim = np.array([float(np.median(r.vmax)) for r in routes])
    v_des = lim * rng.uniform(0.85, 1.1, nd)
    big = np.isin(labels[:nd], [LABEL_TRUCK, LABEL_BUS])
    v_des[big] *= 0.85
    a_max = np.where(big, 1.0, rng.uniform(1.5, 2.5, nd))
    b_cmf = np.where(big, 2.0, 2.8)
    t_head = rng.uniform(1.0, 1.6, nd)
    s0 = 1.0
    hl, hw = sizes[:nd, 0] / 2, sizes[:nd, 1] / 2
    s = np.zeros(nd)
    v = np.minimum(v_des, 6.0)
    states = np.zeros((frames, nv, 4))
    if park_rows:
        states[:, nd:] = np.asarray(park_rows)[None]
    ar = np.arange(nd)
    offsets = np.array([n.phase_offset for n in town.nodes])
    look = np.arange(LOOK_N, dtype=np.float64) * LOOK_STEP

    def at(sv: F64, arr: F64) -> F64:
        f = np.clip(sv / DS, 0, pmax - 1.001)
        i0 = f.astype(np.int64)
        w = f - i0
        rows = np.broadcast_to(ar.reshape((-1,) + (1,) * (sv.ndim - 1)), sv.shape)
        if arr.ndim == 3:
            return arr[rows, i0] * (1 - w)[..., None] + arr[rows, i0 + 1] * w[..., None]
        return np.asarray(arr[rows, i0] * (1 - w) + arr[rows, i0 + 1] * w)

    for tick in range(ticks):
        pos = at(s, rxy)
        yaw = np.asarray(rhd[ar, np.clip((s / DS).astype(np.int64), 0, pmax - 1)])
        if tick >= WARMUP_TICKS and (tick - WARMUP_TICKS) % 2 == 0:
            f = (tick - WARMUP_TICKS) // 2
            states[f, :nd] = np.stack([pos[:, 0], pos[:, 1], yaw, v], axis=1)
        sf = s + hl
        pts = at(sf[:, None] + look[None], rxy)  # [nd, M, 2] centreline ahead of the bumper
        gap, v_lead = corridor_gaps(pts, pos, yaw, v, hl, hw, look)
        # Traffic lights: the next stop line ahead; stop for red unless too close to stop.
        ahead = stops[:, :, 0] > sf[:, None] - 0.3
        e = np.argmax(ahead, axis=1)
        has = ahead[ar, e] & np.isfinite(stops[ar, e, 0])
        sline = stops[ar, e]
        ph = (tick * DT + offsets[np.where(has, sline[:, 1], 0).astype(np.int64)]) % town.cycle
        g0 = np.where(sline[:, 2] == 0, 0.0, town.signal_green + town.signal_clear)
        red = has & ~((ph >= g0) & (ph < g0 + town.signal_green))
        gap_stop = sline[:, 0] - sf
        stopping = red & (gap_stop > v * v / (2 * 4.0) - 0.3)

        def idm(gp: F64, vl: F64, v: F64 = v) -> F64:
            ss = s0 + v * t_head + v * (v - vl) / (2 * np.sqrt(a_max * b_cmf))
            inter = (np.maximum(ss, 0) / np.maximum(gp, 0.05)) ** 2
            return np.asarray(a_max * (1 - (v / v_des) ** 4 - inter))

        acc = idm(gap, v_lead)
        acc = np.minimum(acc, np.where(stopping, idm(gap_stop, np.zeros(nd)), np.inf))
        # Curvature speed limits ahead: brake comfortably to reach them in time.
        vm = at(sf[:, None] + look[None], rvm[..., None])[..., 0]
        v_ok = np.sqrt(vm**2 + 2 * 2.0 * look[None]).min(axis=1)
        acc = np.minimum(acc, np.where(v > v_ok, -np.minimum(4.0, (v - v_ok) / 0.5), np.inf))
        acc = np.clip(acc, -8.0, a_max)
        v_new = np.maximum(0.0, v + acc * DT)
        s = s + 0.5 * (v + v_new) * DT
        v = v_new
    bev = [np.concatenate([st[:, :2], sizes[:, :2], st[:, 2:3]], 1) for st in states]
    if any_overlap(bev[0][nd:]):  # the parked vehicles, the same in every frame
        return None
    if any(any_overlap(b, movers=nd) for b in bev):  # the driving ones first: pairs with them
        return None
    # CAVs: driving cars; the ego is the one with the most cars within range throughout.
    comm = float(rng.uniform(45, 70))
    cars = np.nonzero(labels[:nd] == LABEL_CAR)[0]
    if len(cars) < cavs:
        return None
    xy = states[:, cars, :2]
    dmax = np.hypot(
        xy[:, :, None, 0] - xy[:, None, :, 0], xy[:, :, None, 1] - xy[:, None, :, 1]
    ).max(axis=0)
    moving = states[:, cars, 3].mean(axis=0) > 1.0
    ok = (dmax < comm) & moving[None] & moving[:, None]
    counts = ok.sum(axis=1) - 1
    if counts.max() < cavs - 1:
        return None
    best = np.nonzero(counts >= cavs - 1)[0]
    ego = int(best[int(rng.integers(0, len(best)))])
    partners = [int(j) for j in np.nonzero(ok[ego])[0] if j != ego]
    chosen = [ego, *(int(x) for x in rng.choice(partners, cavs - 1, replace=False))]
    cav_idx = [int(cars[c]) for c in chosen]
    # Actor ids: CAVs get 3-digit ids in increasing order (ego first); others 4-digit ids.
    ids = np.asarray(rng.choice(np.arange(1000, 10000), nv, replace=False), np.int64)
    cav_ids = np.sort(rng.choice(np.arange(100, 1000), cavs, replace=False))
    ids[cav_idx] = cav_ids
    driving = np.zeros(nv, bool)
    driving[:nd] = True
    return Traffic(ids, labels, sizes, states, driving, tuple(cav_idx), comm)


def vehicle_primitives(state: F64, sizes: F64, labels: NDArray[np.uint8], refl: F64) -> Primitives:
    """Ray-castable shapes of vehicles at one frame: a lower body and a cabin / cargo box each.

    state float64[V, 4] (x, y, yaw, speed), sizes [V, 3] (l, w, h), refl [V]; owner = index.
    Both boxes lie inside the vehicle's ground-truth box; the body clears the ground a little.
    """
    n = len(state)
    x, y, yaw = state[:, 0], state[:, 1], state[:, 2]
    length, width, height = sizes[:, 0], sizes[:, 1], sizes[:, 2]
    c, s = np.cos(yaw), np.sin(yaw)
    big = np.isin(labels, [LABEL_TRUCK, LABEL_BUS])
    van = labels == LABEL_VAN
    clear = np.where(big, 0.45, 0.22)
    body_top = np.where(big, np.where(labels == LABEL_BUS, height, 0.55 * height),
                        np.where(van, 0.5, 0.58) * height)  # fmt: skip
    # Upper part: car cabin (short, set back), van roof (long), truck cargo box (rear).
    up_len = np.where(labels == LABEL_CAR, 0.52, np.where(van, 0.82, 0.7)) * length
    up_off = np.where(labels == LABEL_CAR, -0.06, np.where(van, -0.08, -0.13)) * length
    up_w = np.where(big, 1.0, 0.92) * width
    up_len = np.where(labels == LABEL_BUS, length, up_len)
    up_off = np.where(labels == LABEL_BUS, 0.0, up_off)
    boxes = np.zeros((2 * n, 7))
    boxes[:n] = np.stack(
        [x, y, (clear + body_top) / 2, length, width, body_top - clear, yaw], axis=1
    )
    boxes[n:] = np.stack(
        [x + c * up_off, y + s * up_off, (body_top + height) / 2, up_len, up_w,
         np.maximum(height - body_top, 0.05), yaw],
        axis=1,
    )  # fmt: skip
    own = np.arange(n, dtype=np.int64)
    return Primitives(boxes, np.concatenate([refl, refl]), np.concatenate([own, own]))
