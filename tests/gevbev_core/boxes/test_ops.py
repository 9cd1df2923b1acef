"""Box ops against shapely and loop references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

from gevbev_core.boxes import (
    box_corners_3d,
    box_corners_bev,
    boxes_iou_3d,
    boxes_iou_bev,
    decode_boxes,
    enclosing_aabb_bev,
    encode_boxes,
    nms_bev,
    points_in_any_box,
    points_in_boxes,
)


def random_boxes(rng, n, extent=10.0):
    b = np.zeros((n, 7))
    b[:, :2] = rng.uniform(-extent, extent, (n, 2))
    b[:, 2] = rng.uniform(-1, 2, n)
    b[:, 3] = rng.uniform(1.0, 6.0, n)
    b[:, 4] = rng.uniform(0.5, 3.0, n)
    b[:, 5] = rng.uniform(1.0, 3.0, n)
    b[:, 6] = rng.uniform(-math.pi, math.pi, n)
    return b


def poly(box):
    x, y, _, ln, w, _, t = box
    c, s = math.cos(t), math.sin(t)
    pts = [
        (x + c * a - s * b, y + s * a + c * b)
        for a, b in [(ln / 2, w / 2), (-ln / 2, w / 2), (-ln / 2, -w / 2), (ln / 2, -w / 2)]
    ]
    return Polygon(pts)


def shapely_iou(a, b):
    out = np.zeros((len(a), len(b)))
    for i, ba in enumerate(a):
        for j, bb in enumerate(b):
            pa, pb = poly(ba), poly(bb)
            inter = pa.intersection(pb).area
            out[i, j] = inter / (pa.area + pb.area - inter)
    return out


def test_round_trip_random_and_opposite_directions():
    rng = np.random.default_rng(0)
    g = random_boxes(rng, 200)
    a = random_boxes(rng, 200)
    a[:100, 6] = g[:100, 6] + math.pi  # opposite direction
    a[100:110, 6] = g[100:110, 6] + math.pi / 2  # the tie between the two hypotheses
    a[110:120, 6] = g[110:120, 6]
    dec = decode_boxes(encode_boxes(g, a), a)
    np.testing.assert_allclose(dec[:, :6], g[:, :6], atol=1e-9)
    dyaw = (dec[:, 6] - g[:, 6] + math.pi) % (2 * math.pi) - math.pi
    np.testing.assert_allclose(dyaw, 0.0, atol=1e-9)
    assert (dec[:, 6] >= -math.pi).all() and (dec[:, 6] < math.pi).all()
    gt, at = torch.from_numpy(g), torch.from_numpy(a)
    torch.testing.assert_close(decode_boxes(encode_boxes(gt, at), at)[:, :6], gt[:, :6])


def test_encoding_hand_values_and_hypothesis_choice():
    a = np.array([[0.0, 0.0, 1.6, 4.0, 3.0, 2.0, 0.0]])
    g = np.array([[5.0, -2.5, 2.6, 8.0, 3.0, 1.0, math.pi]])
    e = encode_boxes(g, a)
    np.testing.assert_allclose(e[0, :6], [1.0, -0.5, 0.5, math.log(2), 0.0, math.log(0.5)])
    # g = a + pi: the reversed pair is (0, 0) and is the one chosen.
    np.testing.assert_allclose(e[0, 6:], [-2.0, 0.0, 0.0, 0.0], atol=1e-12)
    noisy = e.copy()
    noisy[0, 6:] = [0.3, 0.9, 0.1, -0.2]  # first pair is bigger: second pair decides
    yaw = decode_boxes(noisy, a)[0, 6]
    assert yaw == pytest.approx(math.atan2(-0.2 - 0.0, 0.1 - 1.0))


def test_corners_and_aabb():
    b = np.array([[1.0, 2.0, 0.5, 4.0, 2.0, 1.0, math.pi / 2]])
    c = box_corners_bev(b)[0]
    np.testing.assert_allclose(c, [[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]], atol=1e-12)
    assert Polygon(c).exterior.is_ccw
    c3 = box_corners_3d(b)[0]
    np.testing.assert_allclose(c3[:4, 2], 0.0)
    np.testing.assert_allclose(c3[4:, 2], 1.0)
    np.testing.assert_allclose(enclosing_aabb_bev(b), [[0.0, 0.0, 2.0, 4.0]], atol=1e-12)


@pytest.fixture(params=["direct", "neighbour search"])
def candidate_path(request, monkeypatch):
    """Run a test with both of _candidate_pairs' ways to find the pairs."""
    from gevbev_core.boxes import ops

    if request.param == "neighbour search":
        monkeypatch.setattr(ops, "_DIRECT_PAIRS", 0)
    return request.param


def test_rotated_iou_against_shapely(candidate_path):
    rng = np.random.default_rng(1)
    a = random_boxes(rng, 40, extent=4.0)
    b = random_boxes(rng, 35, extent=4.0)
    b[:10] = a[:10]  # identical boxes
    b[10:15] = a[10:15]
    b[10:15, 6] += math.pi  # the same footprint reversed
    b[15:20] = a[15:20]
    b[15:20, 0] += b[15:20, 3] * np.cos(b[15:20, 6])  # touching / shifted by a length
    ref = shapely_iou(a, b)
    got = boxes_iou_bev(a, b)
    assert got.shape == (40, 35)
    np.testing.assert_allclose(got, ref, atol=1e-9)
    np.testing.assert_allclose(np.diag(got)[:15], 1.0, atol=1e-9)


def test_iou_axis_aligned_hand_case_and_3d():
    a = np.array([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    b = np.array([[1.0, 0.0, 1.0, 2.0, 2.0, 2.0, 0.0]])
    assert boxes_iou_bev(a, b)[0, 0] == pytest.approx(2 / 6)
    assert boxes_iou_3d(a, b)[0, 0] == pytest.approx(2 / 14)
    assert boxes_iou_bev(a, np.zeros((0, 7))).shape == (1, 0)
    assert boxes_iou_bev(np.zeros((0, 7)), b).shape == (0, 1)


def slow_nms(boxes, scores, thr):
    order = sorted(range(len(boxes)), key=lambda i: (-scores[i], i))
    keep = []
    for i in order:
        if all(shapely_iou(boxes[[i]], boxes[[k]])[0, 0] <= thr for k in keep):
            keep.append(i)
    return keep


@pytest.mark.parametrize("thr", [0.1, 0.3, 0.7])
def test_nms_against_loop(thr, candidate_path):
    rng = np.random.default_rng(2)
    b = random_boxes(rng, 60, extent=5.0)
    s = rng.random(60)
    s[5] = s[6]  # a score tie
    np.testing.assert_array_equal(nms_bev(b, s, thr), slow_nms(b, s, thr))


def test_candidate_paths_give_the_same_iou(monkeypatch):
    """Anchor-like axis-aligned boxes on a grid against rotated GT boxes: the direct test and
    the neighbour search find the same overlaps (IoU matrices equal to the last bit)."""
    from gevbev_core.boxes import ops

    rng = np.random.default_rng(3)
    xy = np.stack(np.meshgrid(np.arange(-20, 20, 0.8), np.arange(-20, 20, 0.8)), -1)
    anchors = np.zeros((xy.size // 2, 7))
    anchors[:, :2] = xy.reshape(-1, 2)
    anchors[:, 3:6] = (3.9, 1.6, 1.56)
    anchors[1::2, 6] = math.pi / 2
    gt = random_boxes(rng, 50, extent=20.0)
    direct = boxes_iou_bev(anchors, gt)
    monkeypatch.setattr(ops, "_DIRECT_PAIRS", 0)
    searched = boxes_iou_bev(anchors, gt)
    assert (direct > 0).sum() > 500
    np.testing.assert_array_equal(direct, searched)


def test_nms_empty_and_single():
    assert nms_bev(np.zeros((0, 7)), np.zeros(0), 0.5).shape == (0,)
    one = random_boxes(np.random.default_rng(0), 1)
    np.testing.assert_array_equal(nms_bev(one, [0.3], 0.5), [0])


def test_points_in_boxes_against_loop():
    rng = np.random.default_rng(3)
    b = random_boxes(rng, 12, extent=5.0)
    p = np.concatenate([rng.uniform(-8, 8, (400, 2)), rng.uniform(-1, 3, (400, 1))], 1)
    ref = np.zeros((400, 12), bool)
    ref2 = np.zeros((400, 12), bool)
    for i, q in enumerate(p):
        for j, box in enumerate(b):
            c, s = math.cos(box[6]), math.sin(box[6])
            lx = c * (q[0] - box[0]) + s * (q[1] - box[1])
            ly = -s * (q[0] - box[0]) + c * (q[1] - box[1])
            ref2[i, j] = abs(lx) <= box[3] / 2 and abs(ly) <= box[4] / 2
            ref[i, j] = ref2[i, j] and abs(q[2] - box[2]) <= box[5] / 2
    np.testing.assert_array_equal(points_in_boxes(p, b), ref)
    np.testing.assert_array_equal(points_in_boxes(p[:, :2], b), ref2)
    np.testing.assert_array_equal(points_in_any_box(p[:, :2], b), ref2.any(1))
    assert ref.any() and ref2.sum() > ref.sum()
    assert points_in_boxes(p, np.zeros((0, 7))).shape == (400, 0)
    assert points_in_any_box(np.zeros((0, 2)), b).shape == (0,)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"\[N, 7\]"):
        boxes_iou_bev(np.zeros((3, 6)), np.zeros((1, 7)))
    with pytest.raises(ValueError, match="scores"):
        nms_bev(np.zeros((2, 7)), np.zeros(3), 0.5)
