"""Box ops on [N, 7] = x, y, z, l, w, h, yaw boxes (REP-103): encoding, corners, IoU, NMS."""

from __future__ import annotations

from typing import overload

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from gevbev_core.evidential.neighbours import neighbour_pairs

__all__ = [
    "box_corners_3d",
    "box_corners_bev",
    "boxes_iou_3d",
    "boxes_iou_bev",
    "decode_boxes",
    "enclosing_aabb_bev",
    "encode_boxes",
    "nms_bev",
    "points_in_any_box",
    "points_in_boxes",
]

F64 = NDArray[np.float64]
Fl = NDArray[np.floating]
_EPS = 1e-9
_CHUNK = 2_000_000  # point-box pairs per chunk in points_in_boxes
_PAIR_CHUNK = 4_096  # box pairs per chunk of the polygon clipping
#: _candidate_pairs tests every pair at once when one side has at most _DIRECT_FEW boxes and
#: there are at most _DIRECT_PAIRS pairs (~25 MB of temporaries)
_DIRECT_FEW = 128
_DIRECT_PAIRS = 1 << 20


def _boxes(b: Fl, what: str = "boxes") -> F64:
    arr = np.asarray(b, np.float64)
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise ValueError(f"{what} must be [N, 7] = x, y, z, l, w, h, yaw, got {arr.shape}")
    return arr


# ---------------------------------------------------------------- encoding (paper Eq. box_enc1-3)


def _encode_t(boxes: Tensor, anchors: Tensor) -> Tensor:
    xg, yg, zg, lg, wg, hg, tg = boxes.unbind(-1)
    xa, ya, za, la, wa, ha, ta = anchors.unbind(-1)
    d = torch.sqrt(la * la + wa * wa)
    ca, sa, cg, sg = torch.cos(ta), torch.sin(ta), torch.cos(tg), torch.sin(tg)
    # cos/sin differences to the anchor angle and to the anchor angle + pi (cos(a+pi) = -cos a).
    return torch.stack(
        [
            (xg - xa) / d,
            (yg - ya) / d,
            (zg - za) / ha,
            torch.log(lg / la),
            torch.log(wg / wa),
            torch.log(hg / ha),
            cg - ca,
            sg - sa,
            cg + ca,
            sg + sa,
        ],
        dim=-1,
    )


def _decode_t(deltas: Tensor, anchors: Tensor) -> Tensor:
    xa, ya, za, la, wa, ha, ta = anchors.unbind(-1)
    d = torch.sqrt(la * la + wa * wa)
    ca, sa = torch.cos(ta), torch.sin(ta)
    c0, s0, c1, s1 = deltas[..., 6], deltas[..., 7], deltas[..., 8], deltas[..., 9]
    # The hypothesis (anchor direction or its reverse) with the smaller offset magnitude wins.
    use0 = c0 * c0 + s0 * s0 <= c1 * c1 + s1 * s1
    vx = torch.where(use0, c0 + ca, c1 - ca)
    vy = torch.where(use0, s0 + sa, s1 - sa)
    yaw = torch.atan2(vy, vx)
    yaw = torch.remainder(yaw + torch.pi, 2 * torch.pi) - torch.pi
    return torch.stack(
        [
            deltas[..., 0] * d + xa,
            deltas[..., 1] * d + ya,
            deltas[..., 2] * ha + za,
            torch.exp(deltas[..., 3]) * la,
            torch.exp(deltas[..., 4]) * wa,
            torch.exp(deltas[..., 5]) * ha,
            yaw,
        ],
        dim=-1,
    )


@overload
def encode_boxes(boxes: Tensor, anchors: Tensor) -> Tensor: ...
@overload
def encode_boxes(boxes: Fl, anchors: Fl) -> F64: ...
def encode_boxes(boxes: Tensor | Fl, anchors: Tensor | Fl) -> Tensor | F64:
    """Regression targets [..., 10] of boxes [..., 7] against anchors [..., 7].

    Layout: [dx / d_a, dy / d_a, dz / h_a, log(l / l_a), log(w / w_a), log(h / h_a),
    cos g - cos a, sin g - sin a, cos g - cos(a + pi), sin g - sin(a + pi)] with
    d_a = sqrt(l_a^2 + w_a^2) the anchor's BEV diagonal (columns 0-5: H_reg, 6-9: H_dir).
    Torch in gives torch out (differentiable); numpy in gives float64 numpy out.
    """
    if isinstance(boxes, Tensor) and isinstance(anchors, Tensor):
        return _encode_t(boxes, anchors)
    if isinstance(boxes, Tensor) or isinstance(anchors, Tensor):
        raise TypeError("encode_boxes: give boxes and anchors both as torch or both as numpy")
    out = _encode_t(torch.from_numpy(_boxes(boxes)), torch.from_numpy(_boxes(anchors, "anchors")))
    return out.numpy()


@overload
def decode_boxes(deltas: Tensor, anchors: Tensor) -> Tensor: ...
@overload
def decode_boxes(deltas: Fl, anchors: Fl) -> F64: ...
def decode_boxes(deltas: Tensor | Fl, anchors: Tensor | Fl) -> Tensor | F64:
    """Boxes [..., 7] (yaw in [-pi, pi)) from deltas [..., 10] (encode_boxes layout).

    Direction: g is recovered from the first pair (anchor angle a) when
    |(c0, s0)| <= |(c1, s1)|, else from the second (a + pi); yaw = atan2 of the recovered
    (cos, sin) vector, so unnormalised predictions decode too. decode(encode(g, a), a) == g.
    """
    if isinstance(deltas, Tensor) and isinstance(anchors, Tensor):
        return _decode_t(deltas, anchors)
    if isinstance(deltas, Tensor) or isinstance(anchors, Tensor):
        raise TypeError("decode_boxes: give deltas and anchors both as torch or both as numpy")
    dl = np.asarray(deltas, np.float64)
    if dl.ndim != 2 or dl.shape[1] != 10:
        raise ValueError(f"deltas must be [N, 10] (encode_boxes layout), got {dl.shape}")
    return _decode_t(torch.from_numpy(dl), torch.from_numpy(_boxes(anchors, "anchors"))).numpy()


# --------------------------------------------------------------------------------- geometry


def box_corners_bev(boxes: Fl) -> F64:
    """Float64[N, 4, 2] BEV corners, counter-clockwise from (+l/2, +w/2) in the box frame."""
    b = _boxes(boxes)
    sx = np.array([1.0, -1.0, -1.0, 1.0]) * 0.5
    sy = np.array([1.0, 1.0, -1.0, -1.0]) * 0.5
    lx = b[:, 3:4] * sx  # [N, 4]
    ly = b[:, 4:5] * sy
    c, s = np.cos(b[:, 6:7]), np.sin(b[:, 6:7])
    return np.stack([b[:, 0:1] + c * lx - s * ly, b[:, 1:2] + s * lx + c * ly], axis=-1)


def box_corners_3d(boxes: Fl) -> F64:
    """Float64[N, 8, 3] corners: the BEV corners at z - h/2 (0-3), then at z + h/2 (4-7)."""
    b = _boxes(boxes)
    bev = box_corners_bev(b)
    zlo = np.repeat((b[:, 2] - b[:, 5] / 2)[:, None, None], 4, axis=1)
    zhi = zlo + b[:, 5][:, None, None]
    return np.concatenate([np.concatenate([bev, zlo], 2), np.concatenate([bev, zhi], 2)], 1)


def enclosing_aabb_bev(boxes: Fl) -> F64:
    """Float64[N, 4] = (x_min, y_min, x_max, y_max) of the boxes' BEV footprints."""
    corners = box_corners_bev(boxes)
    return np.concatenate([corners.min(axis=1), corners.max(axis=1)], axis=1)


def _cross(a: F64, b: F64) -> F64:
    return np.asarray(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0], np.float64)


def _intersection_area(pa: F64, pb: F64) -> F64:
    """Float64[K] overlap areas of convex CCW quads pa, pb [K, 4, 2], pair by pair.

    The overlap polygon's vertices are the corners of each quad inside the other and the
    edge-edge crossings; they are sorted by angle about their mean and summed by shoelace.
    """
    k = len(pa)
    ea = np.roll(pa, -1, axis=1) - pa  # edges [K, 4, 2]
    eb = np.roll(pb, -1, axis=1) - pb
    # Corner i of one quad is inside the other when it is left of (or on) every edge j.
    a_in_b = (_cross(eb[:, None], pa[:, :, None] - pb[:, None]) >= -_EPS).all(2)  # [K, 4]
    b_in_a = (_cross(ea[:, None], pb[:, :, None] - pa[:, None]) >= -_EPS).all(2)
    r, s = ea[:, :, None], eb[:, None]  # [K, 4, 1, 2], [K, 1, 4, 2]
    qp = pb[:, None] - pa[:, :, None]  # [K, 4, 4, 2]
    den = _cross(r, s)
    ok = np.abs(den) > _EPS
    safe = np.where(ok, den, 1.0)
    t = _cross(qp, s) / safe
    u = _cross(qp, r) / safe
    ok &= (t >= -_EPS) & (t <= 1 + _EPS) & (u >= -_EPS) & (u <= 1 + _EPS)
    cross_pts = pa[:, :, None] + t[..., None] * r  # [K, 4, 4, 2]
    pts = np.concatenate([pa, pb, cross_pts.reshape(k, 16, 2)], axis=1)  # [K, 24, 2]
    valid = np.concatenate([a_in_b, b_in_a, ok.reshape(k, 16)], axis=1)
    n = valid.sum(1)
    mean = (pts * valid[..., None]).sum(1) / np.maximum(n, 1)[:, None]
    ang = np.arctan2(pts[..., 1] - mean[:, None, 1], pts[..., 0] - mean[:, None, 0])
    order = np.argsort(np.where(valid, ang, np.inf), axis=1)
    srt = np.take_along_axis(pts, order[..., None], axis=1)
    vs = np.take_along_axis(valid, order, axis=1)
    # Invalid slots repeat the first vertex: their shoelace terms vanish.
    srt = np.where(vs[..., None], srt, srt[:, :1])
    area = 0.5 * np.abs(_cross(srt, np.roll(srt, -1, axis=1)).sum(1))
    return np.asarray(np.where(n >= 3, area, 0.0), np.float64)


def _candidate_pairs(a: F64, b: F64) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Pairs (i, j) whose BEV footprints can overlap: their circumscribed circles (radius:
    half the diagonal) come closer than the largest sum of radii, and their enclosing
    rectangles touch. A few boxes against many (a sample's GT boxes against its anchors, up
    to _DIRECT_PAIRS pairs) are tested all at once; larger or square sets (NMS of up to 1000
    candidates) go through a neighbour search on the centres, whose cost grows with N + M."""
    ra = 0.5 * np.hypot(a[:, 3], a[:, 4])
    rb = 0.5 * np.hypot(b[:, 3], b[:, 4])
    reach = float(ra.max() + rb.max()) * (1 + 1e-9) + 1e-9
    if min(len(a), len(b)) <= _DIRECT_FEW and len(a) * len(b) <= _DIRECT_PAIRS:
        d = a[:, None, :2] - b[None, :, :2]
        i, j = (k.astype(np.intp) for k in np.nonzero(np.einsum("ijk,ijk->ij", d, d) < reach**2))
    else:
        i, j = neighbour_pairs(a[:, :2], b[:, :2], reach)
    ba, bb = enclosing_aabb_bev(a), enclosing_aabb_bev(b)
    keep = (ba[i, 0] <= bb[j, 2]) & (bb[j, 0] <= ba[i, 2])
    keep &= (ba[i, 1] <= bb[j, 3]) & (bb[j, 1] <= ba[i, 3])
    return i[keep], j[keep]


def _pair_areas(ca: F64, cb: F64, i: NDArray[np.intp], j: NDArray[np.intp]) -> F64:
    """Float64[K] overlap areas of corners ca[i] and cb[j] [*, 4, 2], in cache-sized chunks."""
    return np.concatenate(
        [np.zeros(0)]
        + [
            _intersection_area(ca[i[s : s + _PAIR_CHUNK]], cb[j[s : s + _PAIR_CHUNK]])
            for s in range(0, len(i), _PAIR_CHUNK)
        ]
    )


def _overlap_pairs(a: F64, b: F64) -> tuple[NDArray[np.intp], NDArray[np.intp], F64]:
    """Pairs (i, j) whose BEV footprints can overlap, and their intersection areas."""
    i, j = _candidate_pairs(a, b)
    return i, j, _pair_areas(box_corners_bev(a), box_corners_bev(b), i, j)


def _pair_iou(
    a: F64, b: F64, i: NDArray[np.intp], j: NDArray[np.intp], inter: F64, *, three_d: bool
) -> F64:
    """IoU float64[K] of the pairs (i, j) from their BEV intersection areas."""
    size_a, size_b = a[i, 3] * a[i, 4], b[j, 3] * b[j, 4]
    if three_d:
        lo = np.maximum(a[i, 2] - a[i, 5] / 2, b[j, 2] - b[j, 5] / 2)
        hi = np.minimum(a[i, 2] + a[i, 5] / 2, b[j, 2] + b[j, 5] / 2)
        inter = inter * np.clip(hi - lo, 0.0, None)
        size_a, size_b = size_a * a[i, 5], size_b * b[j, 5]
    union = size_a + size_b - inter
    iou = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
    return np.asarray(np.clip(iou, 0.0, 1.0), np.float64)


def _iou(a: F64, b: F64, three_d: bool) -> tuple[NDArray[np.intp], NDArray[np.intp], F64]:
    if len(a) == 0 or len(b) == 0:
        return np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0)
    i, j, inter = _overlap_pairs(a, b)
    return i, j, _pair_iou(a, b, i, j, inter, three_d=three_d)


def boxes_iou_bev(boxes_a: Fl, boxes_b: Fl) -> F64:
    """Float64[N, M] rotated BEV IoU of boxes_a [N, 7] with boxes_b [M, 7]."""
    a, b = _boxes(boxes_a, "boxes_a"), _boxes(boxes_b, "boxes_b")
    out = np.zeros((len(a), len(b)))
    i, j, iou = _iou(a, b, three_d=False)
    out[i, j] = iou
    return out


def boxes_iou_3d(boxes_a: Fl, boxes_b: Fl) -> F64:
    """Float64[N, M] 3D IoU of upright boxes (BEV overlap area x z overlap)."""
    a, b = _boxes(boxes_a, "boxes_a"), _boxes(boxes_b, "boxes_b")
    out = np.zeros((len(a), len(b)))
    i, j, iou = _iou(a, b, three_d=True)
    out[i, j] = iou
    return out


def nms_bev(boxes: Fl, scores: Fl, iou_threshold: float) -> NDArray[np.int64]:
    """Greedy rotated-BEV NMS: int64[K] kept indices, highest score first.

    A box is dropped when its BEV IoU with an already kept, higher-scored box exceeds
    iou_threshold (ties in score keep the lower index first).
    """
    b = _boxes(boxes)
    sc = np.asarray(scores, np.float64).reshape(-1)
    if len(sc) != len(b):
        raise ValueError(f"nms_bev: {len(b)} boxes but {len(sc)} scores")
    order = np.argsort(-sc, kind="stable")
    if len(b) == 0:
        return np.zeros(0, np.int64)
    sb = b[order]
    # Candidates by enclosing rectangles (cheap); exact overlaps only for the pairs of a kept
    # box with a later box that is still in, which is what the greedy order looks at.
    i, j = _candidate_pairs(sb, sb)
    sel = j > i
    i, j = i[sel], j[sel]
    srt = np.argsort(i, kind="stable")
    i, j = i[srt], j[srt]
    starts = np.searchsorted(i, np.arange(len(sb) + 1))
    corners = box_corners_bev(sb)
    suppressed = np.zeros(len(sb), bool)
    keep: list[int] = []
    for k in range(len(sb)):  # over boxes, not points: the greedy order is sequential
        if suppressed[k]:
            continue
        keep.append(k)
        later = j[starts[k] : starts[k + 1]]
        later = later[~suppressed[later]]
        if len(later):
            ks = np.full(len(later), k, np.intp)
            inter = _pair_areas(corners, corners, ks, later)
            iou = _pair_iou(sb, sb, ks, later, inter, three_d=False)
            suppressed[later[iou > iou_threshold]] = True
    return order[np.array(keep, np.int64)].astype(np.int64)


def points_in_boxes(points: Fl, boxes: Fl) -> NDArray[np.bool_]:
    """Bool[P, N]: point p inside box n (boundary included).

    points float[P, 2] tests the BEV footprint only; float[P, 3] also needs
    |z - z_box| <= h / 2.
    """
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise ValueError(f"points must be [P, 2] or [P, 3], got {pts.shape}")
    b = _boxes(boxes)
    out = np.zeros((len(pts), len(b)), bool)
    if len(b) == 0 or len(pts) == 0:
        return out
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    step = max(1, _CHUNK // len(b))
    for lo in range(0, len(pts), step):
        p = pts[lo : lo + step]
        dx = p[:, 0:1] - b[:, 0]
        dy = p[:, 1:2] - b[:, 1]
        inside = np.abs(c * dx + s * dy) <= b[:, 3] / 2
        inside &= np.abs(-s * dx + c * dy) <= b[:, 4] / 2
        if pts.shape[1] == 3:
            inside &= np.abs(p[:, 2:3] - b[:, 2]) <= b[:, 5] / 2
        out[lo : lo + step] = inside
    return out


def points_in_any_box(points: Fl, boxes: Fl) -> NDArray[np.bool_]:
    """Bool[P]: the point lies in at least one box (see points_in_boxes)."""
    return np.asarray(points_in_boxes(points, boxes).any(axis=1), np.bool_)
