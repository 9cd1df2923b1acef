"""Detection stage one: anchors, assignment vs a shapely loop, losses, training, decode, fusion."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import torch
from numpy.typing import NDArray
from shapely.geometry import Polygon

from gevbev_core.boxes.ops import boxes_iou_bev, decode_boxes
from gevbev_core.data.types import GridSpec
from gevbev_core.errors import ConfigError
from gevbev_core.model.heads.anchors import (
    LABEL_IGNORE,
    LABEL_NEG,
    LABEL_POS,
    assign_anchors,
    count_points_in_boxes,
    make_anchors,
)
from gevbev_core.model.heads.det import (
    DetectionHead,
    DetHeadConfig,
    DetOutput,
    late_fusion,
)
from gevbev_core.model.sparse.compress import Sparse2D
from gevbev_core.model.sparse.conv import SparseTensor

RES = 0.8
STEPS = 20  # optimizer steps of the tiny training case
CAR = (4.41, 1.98, 1.64)


def make_p4(
    cells: list[tuple[int, int, int]] | NDArray[np.int64],
    features: torch.Tensor | None = None,
    *,
    batch_size: int = 1,
    shape: tuple[int, int] = (40, 40),
    origin: float = -16.0,
    channels: int = 64,
    seed: int = 0,
) -> Sparse2D:
    """Sparse2D at 0.8 m cells from (b, y, x) cells (sorted here), given or random features."""
    c = torch.as_tensor(np.asarray(cells, np.int64).reshape(-1, 3))
    key = (c[:, 0] * shape[0] + c[:, 1]) * shape[1] + c[:, 2]
    order = torch.argsort(key)
    c = c[order].to(torch.int32)
    if features is None:
        g = torch.Generator().manual_seed(seed)
        feats = torch.randn(len(c), channels, generator=g)
    else:
        feats = features[order]
    grid = GridSpec(RES, shape[1], shape[0], origin, origin)
    return Sparse2D(SparseTensor(feats, c, shape, batch_size), grid, 4)


def box_polygon(b: NDArray[np.float64]) -> Polygon:
    x, y, _, lb, wb, _, yaw = b
    c, s = math.cos(yaw), math.sin(yaw)
    pts = [(sx * lb / 2, sy * wb / 2) for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
    return Polygon([(x + c * px - s * py, y + s * px + c * py) for px, py in pts])


def slow_iou(a: NDArray[np.float64], g: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotated BEV IoU, one shapely polygon pair at a time."""
    out = np.zeros((len(a), len(g)))
    for i in range(len(a)):
        pa = box_polygon(a[i])
        for j in range(len(g)):
            pb = box_polygon(g[j])
            inter = pa.intersection(pb).area
            out[i, j] = inter / (pa.area + pb.area - inter)
    return out


def slow_assign(
    a: NDArray[np.float64],
    g: NDArray[np.float64],
    used: NDArray[np.bool_],
    *,
    pos_iou: float,
    neg_iou: float,
    best_min: float | None,
) -> tuple[list[int], list[int]]:
    """Labels and matched GT per anchor by explicit loops (no negative subsampling)."""
    iou = slow_iou(a, g)
    labels, match = [LABEL_IGNORE] * len(a), [-1] * len(a)
    for i in range(len(a)):
        best, best_j = -1.0, -1
        for j in range(len(g)):
            if used[j] and iou[i, j] > best:
                best, best_j = iou[i, j], j
        if best > pos_iou:
            labels[i], match[i] = LABEL_POS, best_j
    if best_min is not None:
        for j in range(len(g)):
            if not used[j]:
                continue
            i_best = max(range(len(a)), key=lambda i: (iou[i, j], -i))
            if iou[i_best, j] >= best_min:
                labels[i_best], match[i_best] = LABEL_POS, j
    for i in range(len(a)):
        if labels[i] != LABEL_POS and all(iou[i, j] < neg_iou for j in range(len(g))):
            labels[i] = LABEL_NEG
    return labels, match


# ------------------------------------------------------------------------------------ anchors


def test_anchors_only_at_active_cells() -> None:
    cells = [(0, 3, 5), (0, 20, 1), (1, 0, 0), (1, 39, 39)]
    p4 = make_p4(cells, batch_size=2)
    head = DetectionHead().eval()
    out = head(p4)
    assert out.anchors.shape == (4, 2, 7) and out.cls.shape == (4, 2)
    assert out.reg.shape == (4, 2, 6) and out.dir.shape == (4, 2, 4) and out.iou.shape == (4, 2)
    assert out.batch.tolist() == [0, 0, 1, 1]
    for row, (_, r, c) in enumerate(sorted(cells)):
        x, y = -16.0 + (c + 0.5) * RES, -16.0 + (r + 0.5) * RES
        for k, yaw in enumerate((0.0, math.pi / 2)):
            expected = [x, y, -1.1, *CAR, yaw]
            np.testing.assert_allclose(out.anchors[row, k].numpy(), expected, atol=1e-6)
    assert out.sample_rows(0) == slice(0, 2) and out.sample_rows(1) == slice(2, 4)


def test_make_anchors_custom_yaws() -> None:
    a = make_anchors(torch.tensor([[1.0, 2.0]]), (3.9, 1.6, 1.56), -1.0, (0.0, 1.0, 2.0))
    assert a.shape == (1, 3, 7) and a.dtype == torch.float32
    np.testing.assert_allclose(a[0, :, 6].numpy(), [0.0, 1.0, 2.0])


# --------------------------------------------------------------------------------- assignment


def assignment_case() -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Anchors of a 12 x 12 patch of 0.8 m cells, one used car, one used bus, one unused car."""
    rr, cc = np.meshgrid(np.arange(12), np.arange(12), indexing="ij")
    centres = np.stack([(cc.ravel() + 0.5) * RES, (rr.ravel() + 0.5) * RES], 1)
    anchors = make_anchors(torch.from_numpy(centres), CAR, -1.1, (0.0, math.pi / 2))
    gt = np.array(
        [
            [2.0, 2.0, -1.1, 4.41, 1.98, 1.64, 0.0],  # sits exactly on the anchor of cell (2, 2)
            [6.3, 7.1, -0.3, 12.0, 2.5, 3.2, 2.9],  # bus: no anchor reaches IoU 0.4
            [8.0, 2.4, -1.1, 4.0, 1.8, 1.5, 1.6],  # too few points: not trained on
        ]
    )
    return anchors.numpy().reshape(-1, 7).astype(np.float64), gt, np.array([True, True, False])


def test_assignment_matches_slow_reference() -> None:
    anchors, gt, used = assignment_case()
    for best_min in (None, 0.1):
        asg = assign_anchors(
            anchors,
            gt,
            used,
            pos_iou=0.4,
            neg_iou=0.2,
            num_negatives=10_000,
            best_anchor_min_iou=best_min,
        )
        labels, match = slow_assign(anchors, gt, used, pos_iou=0.4, neg_iou=0.2, best_min=best_min)
        assert asg.labels.tolist() == labels
        assert asg.gt_index.tolist() == match
        n_pos = int((asg.labels == LABEL_POS).sum())
        assert n_pos > 0 and (asg.labels == LABEL_NEG).sum() > 0
        assert (asg.labels == LABEL_IGNORE).sum() > 0
        bus_matched = bool((asg.gt_index == 1).any())
        # The 12 m bus only gets a positive through the best-anchor rule.
        assert bus_matched == (best_min is not None)
    np.testing.assert_allclose(asg.max_iou, slow_iou(anchors, gt)[:, used].max(1), atol=1e-9)


def test_assignment_hand_values() -> None:
    anchors, gt, used = assignment_case()
    asg = assign_anchors(
        anchors, gt, used, pos_iou=0.4, neg_iou=0.2, num_negatives=10_000, best_anchor_min_iou=0.1
    )
    cell = 2 * 12 + 2  # row 2, col 2: centre (2.0, 2.0)
    # yaw-0 anchor identical to the car: IoU 1, positive
    assert asg.labels[2 * cell] == LABEL_POS and asg.gt_index[2 * cell] == 0
    assert asg.max_iou[2 * cell] == pytest.approx(1.0)
    # yaw-90 anchor on it: overlap 1.98^2 over 2 * 4.41 * 1.98 - 1.98^2: IoU 0.29, ignored
    iou90 = 1.98**2 / (2 * 4.41 * 1.98 - 1.98**2)
    assert asg.max_iou[2 * cell + 1] == pytest.approx(iou90)
    assert asg.labels[2 * cell + 1] == LABEL_IGNORE
    # anchors on the unused car are never negatives
    unused_overlap = slow_iou(anchors, gt[2:3])[:, 0] >= 0.2
    assert unused_overlap.any() and not (asg.labels[unused_overlap] == LABEL_NEG).any()
    assert not (asg.gt_index == 2).any()


def test_negative_sampling_subset_and_deterministic() -> None:
    anchors, gt, used = assignment_case()
    full = assign_anchors(
        anchors, gt, used, pos_iou=0.4, neg_iou=0.2, num_negatives=10_000, best_anchor_min_iou=0.1
    )

    def sampled(seed: int) -> NDArray[np.int64]:
        return assign_anchors(
            anchors,
            gt,
            used,
            pos_iou=0.4,
            neg_iou=0.2,
            num_negatives=20,
            best_anchor_min_iou=0.1,
            generator=torch.Generator().manual_seed(seed),
        ).labels

    a, b, c = sampled(1), sampled(1), sampled(2)
    assert (a == LABEL_NEG).sum() == 20
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert (full.labels[a == LABEL_NEG] == LABEL_NEG).all()
    # positives are untouched by the sampling; unsampled negatives become ignored
    assert np.array_equal(a == LABEL_POS, full.labels == LABEL_POS)


def test_assignment_empty_inputs() -> None:
    kw = {"pos_iou": 0.4, "neg_iou": 0.2, "num_negatives": 3, "best_anchor_min_iou": 0.1}
    none = assign_anchors(np.zeros((0, 7)), np.zeros((2, 7)) + 1, None, **kw)  # type: ignore[arg-type]
    assert none.labels.shape == (0,)
    anchors, _, _ = assignment_case()
    no_gt = assign_anchors(anchors, np.zeros((0, 7)), None, **kw)  # type: ignore[arg-type]
    assert (no_gt.labels == LABEL_NEG).sum() == 3 and (no_gt.labels == LABEL_POS).sum() == 0
    all_unused = assign_anchors(anchors, assignment_case()[1], np.zeros(3, bool), **kw)  # type: ignore[arg-type]
    assert (all_unused.labels == LABEL_POS).sum() == 0


def test_count_points_in_boxes() -> None:
    rng = np.random.default_rng(3)
    pts = rng.uniform(-5, 5, (400, 3))
    boxes = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 2.0, 0.7], [3.0, -2.0, 1.0, 2.0, 2.0, 1.0, -0.2]])
    ref = [0, 0]
    for p in pts:
        for j, (x, y, z, lb, wb, hb, yaw) in enumerate(boxes):
            dx, dy = p[0] - x, p[1] - y
            u = math.cos(yaw) * dx + math.sin(yaw) * dy
            v = -math.sin(yaw) * dx + math.cos(yaw) * dy
            if abs(u) <= lb / 2 and abs(v) <= wb / 2 and abs(p[2] - z) <= hb / 2:
                ref[j] += 1
    assert count_points_in_boxes(pts, boxes).tolist() == ref
    assert count_points_in_boxes(np.zeros((0, 3)), boxes).tolist() == [0, 0]


# ------------------------------------------------------------------------------ head and loss


def scene_cells(seed: int = 0) -> tuple[Sparse2D, NDArray[np.float64]]:
    """Two samples; occupied cells around two cars in sample 0 and one in sample 1."""
    gt0 = np.array([[2.0, -1.0, -1.1, 4.5, 1.9, 1.6, 0.3], [-7.0, 6.0, -1.0, 4.2, 1.8, 1.5, 1.8]])
    rng = np.random.default_rng(seed)
    cells = set()
    for b, boxes in ((0, gt0), (1, gt0[:1])):
        for r in range(40):
            for c in range(40):
                x, y = -16 + (c + 0.5) * RES, -16 + (r + 0.5) * RES
                near = any(math.hypot(x - bx[0], y - bx[1]) < 3.5 for bx in boxes)
                if near or rng.random() < 0.15:
                    cells.add((b, r, c))
    return make_p4(sorted(cells), batch_size=2, seed=seed), gt0


def test_targets_encode_decode_reproduces_gt() -> None:
    p4, gt0 = scene_cells()
    head = DetectionHead()
    out = head(p4)
    tgt = head.targets(out, [gt0, gt0[:1]], generator=torch.Generator().manual_seed(0))
    pos = tgt.labels == LABEL_POS
    assert int(pos.sum()) >= 3
    dec = decode_boxes(tgt.deltas[pos].double(), out.anchors[pos].double())
    ref = tgt.gt_boxes[pos].double()
    torch.testing.assert_close(dec[:, :6], ref[:, :6], atol=1e-5, rtol=1e-5)
    dyaw = torch.remainder(dec[:, 6] - ref[:, 6] + math.pi, 2 * math.pi) - math.pi
    assert float(dyaw.abs().max()) < 1e-5
    # every positive's GT is one of its sample's boxes, and each box got a positive
    for b, boxes in ((0, gt0), (1, gt0[:1])):
        rows = out.sample_rows(b)
        got = tgt.gt_boxes[rows][pos[rows]].double().numpy()
        d = np.abs(got[:, None, :] - boxes[None]).max(-1).min(1)
        assert d.max() < 1e-5
        assert len(np.unique(got.round(4), axis=0)) == len(boxes)


def test_min_gt_points_gate() -> None:
    p4, gt0 = scene_cells()
    head = DetectionHead()
    out = head(p4)
    tgt = head.targets(out, [gt0, gt0[:1]], [np.array([3, 4]), np.array([0])])
    pos = tgt.labels == LABEL_POS
    matched = tgt.gt_boxes[pos].double().numpy()
    # only sample 0's second box (4 points) is trained on
    assert len(matched) > 0 and np.allclose(matched, gt0[1], atol=1e-5)
    with pytest.raises(ValueError, match="gt_num_points"):
        head.targets(out, [gt0, gt0[:1]], [np.array([3]), np.array([0])])


def test_loss_finite_and_gradients_reach_all_heads() -> None:
    p4, gt0 = scene_cells()
    head = DetectionHead()
    out = head(p4)
    total, terms = head.loss(out, [gt0, gt0[:1]], generator=torch.Generator().manual_seed(0))
    assert set(terms) == {"cls", "iou", "reg", "dir"}
    assert torch.isfinite(total) and all(float(t.detach()) > 0 for t in terms.values())
    total.backward()
    for name in ("convs", "cls_head", "iou_head", "reg_head", "dir_head"):
        grads = [p.grad for p in getattr(head, name).parameters()]
        assert all(g is not None for g in grads), name
        assert sum(float(g.abs().sum()) for g in grads if g is not None) > 0, name


def test_loss_terms_match_hand_computation() -> None:
    p4, gt0 = scene_cells()
    head = DetectionHead()
    with torch.no_grad():  # non-zero box deltas, so decoded boxes differ from the anchors
        for h in (head.reg_head, head.dir_head):
            last = h[-1]
            assert isinstance(last, torch.nn.Linear)
            last.weight.normal_(0.0, 0.05)
    out = head(p4)
    gts = [gt0, gt0[:1]]
    _, terms = head.loss(out, gts, generator=torch.Generator().manual_seed(3))
    tgt = head.targets(out, gts, generator=torch.Generator().manual_seed(3))
    lab = tgt.labels.reshape(-1).tolist()
    logits = out.cls.detach().double().reshape(-1).tolist()
    bce = [
        -math.log(1 / (1 + math.exp(-z))) if y == 1 else -math.log(1 - 1 / (1 + math.exp(-z)))
        for z, y in zip(logits, lab, strict=True)
        if y >= 0
    ]
    assert float(terms["cls"].detach()) == pytest.approx(sum(bce) / len(bce), rel=1e-5)

    def smooth_l1(x: float, beta: float = 1.0 / 9.0) -> float:
        return 0.5 * x * x / beta if abs(x) < beta else abs(x) - 0.5 * beta

    pos = tgt.labels == LABEL_POS
    pred = decode_boxes(out.deltas[pos].detach().double(), out.anchors[pos].double()).numpy()
    gt = tgt.gt_boxes[pos].double().numpy()
    iou_ref = [slow_iou(pred[i : i + 1], gt[i : i + 1])[0, 0] for i in range(len(pred))]
    iou_pred = out.iou[pos].detach().double().tolist()
    ref = np.mean([smooth_l1(p - q) for p, q in zip(iou_pred, iou_ref, strict=True)])
    assert float(terms["iou"].detach()) == pytest.approx(ref, rel=1e-4)
    for name, sl in (("reg", slice(0, 6)), ("dir", slice(6, 10))):
        d = out.deltas[pos][:, sl].detach().double() - tgt.deltas[pos][:, sl].double()
        ref = np.mean([smooth_l1(v) for v in d.reshape(-1).tolist()])
        assert float(terms[name].detach()) == pytest.approx(ref, rel=1e-4), name


def test_training_raises_positive_scores_above_negatives() -> None:
    torch.manual_seed(0)
    p4, gt0 = scene_cells(seed=1)
    # fabricated features: occupancy of the car footprints (+ enlarged), plus fixed noise
    xy = p4.cell_centers().double().numpy()
    feats = torch.randn(p4.num_cells, 64, generator=torch.Generator().manual_seed(5)) * 0.1
    b = p4.coords[:, 0].numpy()
    for s, boxes in ((0, gt0), (1, gt0[:1])):
        for k, bx in enumerate(boxes):
            d = np.hypot(xy[:, 0] - bx[0], xy[:, 1] - bx[1])
            feats[:, 2 * k] += torch.from_numpy(((d < 2.2) & (b == s)).astype(np.float32))
            feats[:, 2 * k + 1] += torch.from_numpy(((d < 1.0) & (b == s)).astype(np.float32))
    p4 = p4.replace_features(feats)
    head = DetectionHead(DetHeadConfig(num_negatives=128))
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    gen = torch.Generator().manual_seed(0)
    gts = [gt0, gt0[:1]]
    losses = []
    for _ in range(STEPS):
        total, _ = head.loss(head(p4), gts, generator=gen)
        losses.append(float(total.detach()))
        opt.zero_grad()
        total.backward()
        opt.step()
    head.eval()
    with torch.no_grad():
        out = head(p4)
        tgt = head.targets(out, gts, generator=torch.Generator().manual_seed(0))
    prob = torch.sigmoid(out.cls)
    pos = tgt.labels == LABEL_POS
    # every negative, not only the sampled ones
    labels_all = np.concatenate(
        [
            assign_anchors(
                out.anchors[out.sample_rows(s)].reshape(-1, 7).double().numpy(),
                g,
                None,
                pos_iou=0.4,
                neg_iou=0.2,
                num_negatives=10**9,
                best_anchor_min_iou=0.1,
            ).labels
            for s, g in enumerate(gts)
        ]
    ).reshape(-1, 2)
    neg = torch.from_numpy(labels_all == LABEL_NEG)
    assert losses[-1] < 0.5 * losses[0]
    assert float(prob[pos].min()) > float(prob[neg].max())
    # every GT box is found by a decoded, kept detection
    for det, g in zip(head.decode(out), gts, strict=True):
        assert len(det) >= len(g)
        assert (boxes_iou_bev(det.boxes, g).max(axis=0) > 0.5).all()


def detoutput_by_hand() -> tuple[DetectionHead, DetOutput]:
    """Zero deltas (boxes = anchors), cls / iou set per anchor, one sample.

    sigmoid(cls) / rectified (iou^4): cell 0 yaw 0: 0.953 / 0.625; cell 1 yaw 0: 0.881 / 0.881
    (iou 1); cell 2 yaw 0: 0.525 / 0.344; cell 3 yaw 90: 0.982 / 0.644; all others 0.007.
    """
    cells = [(0, 10, 10), (0, 10, 11), (0, 10, 12), (0, 30, 30), (0, 35, 35)]
    p4 = make_p4(cells)
    head = DetectionHead().eval()
    anchors = head.anchors(p4)
    m = len(cells)
    cls = torch.full((m, 2), -5.0)
    iou = torch.full((m, 2), 0.9)
    cls[0, 0], cls[1, 0], cls[2, 0], cls[3, 1] = 3.0, 2.0, 0.1, 4.0
    iou[1, 0] = 1.0
    reg = torch.zeros(m, 2, 6)
    cls[4, 0] = 5.0
    reg[4, 0, 3] = math.log(30.0)  # a 132 m long box: dropped by size_range
    out = DetOutput(p4, p4.coords[:, 0].long(), anchors, cls, iou, reg, torch.zeros(m, 2, 4))
    return head, out


def test_decode_threshold_and_nms_removes_duplicates() -> None:
    head, out = detoutput_by_hand()
    (det,) = head.decode(out)
    prob = torch.sigmoid(out.cls).double()
    rect = prob * out.iou.double().clamp(0, 1) ** 4
    # cells 0, 1, 2 (yaw 0, 0.8 m apart: BEV IoU 0.69 > 0.15) are duplicates of cell 1's box
    assert len(det) == 2
    np.testing.assert_allclose(det.boxes[0], out.anchors[1, 0].double().numpy(), atol=1e-6)
    np.testing.assert_allclose(det.boxes[1], out.anchors[3, 1].double().numpy(), atol=1e-6)
    np.testing.assert_allclose(det.scores, [rect[1, 0], rect[3, 1]], rtol=1e-9)
    np.testing.assert_allclose(det.cls_scores, [prob[1, 0], prob[3, 1]], rtol=1e-9)
    np.testing.assert_allclose(det.ious, [1.0, 0.9], rtol=1e-6)
    # without suppression: the four candidates with sigmoid(cls) > 0.5, by rectified score
    (loose,) = DetectionHead(DetHeadConfig(nms_iou=1.0)).eval().decode(out)
    order = [(1, 0), (3, 1), (0, 0), (2, 0)]
    np.testing.assert_allclose(loose.scores, [float(rect[r]) for r in order], rtol=1e-9)
    # thresholding the rectified score instead: only cell 1 exceeds 0.7
    strict = DetectionHead(DetHeadConfig(threshold_rectified=True, score_threshold=0.7))
    (few,) = strict.eval().decode(out)
    assert len(few) == 1 and few.scores[0] == pytest.approx(float(rect[1, 0]))
    # pre_nms_max keeps the best candidates only
    (top1,) = DetectionHead(DetHeadConfig(pre_nms_max=1)).eval().decode(out)
    assert len(top1) == 1 and top1.scores[0] == pytest.approx(float(rect[1, 0]))


def test_late_fusion_two_cavs_one_box() -> None:
    # CAV 1 sits at (10, 5) in the ego frame, turned +90 deg: T_ego_from_cav1
    t1 = np.array([[0.0, -1.0, 0.0, 10.0], [1.0, 0.0, 0.0, 5.0], [0, 0, 1, 0.2], [0, 0, 0, 1]])
    # CAV 1 sees a car 3 m ahead, heading along its own x: in the ego frame (10, 8), yaw 90 deg
    cav1 = np.array([[3.0, 0.0, -1.1, 4.4, 1.9, 1.6, 0.0]])
    ego = np.array(
        [
            [10.1, 8.05, -0.9, 4.5, 1.9, 1.6, math.pi / 2 + 0.03],  # the same car, worse score
            [-20.0, 0.0, -1.1, 4.4, 1.9, 1.6, 0.0],  # seen by the ego only
        ]
    )
    fused = late_fusion([ego, cav1], [np.array([0.7, 0.6]), np.array([0.9])], [np.eye(4), t1])
    assert len(fused) == 2
    np.testing.assert_allclose(fused.boxes[0], [10.0, 8.0, -0.9, 4.4, 1.9, 1.6, math.pi / 2])
    np.testing.assert_allclose(fused.boxes[1], ego[1])
    assert fused.source.tolist() == [1, 0]
    np.testing.assert_allclose(fused.scores, [0.9, 0.6])
    # yaw wraps into [-pi, pi)
    flipped = late_fusion([cav1], [np.array([0.5])], [t1 @ np.diag([-1.0, -1.0, 1.0, 1.0])])
    assert flipped.boxes[0, 6] == pytest.approx(-math.pi / 2)
    with pytest.raises(ValueError, match="one of each per CAV"):
        late_fusion([ego], [], [np.eye(4)])
    with pytest.raises(ValueError, match="CAV 0"):
        late_fusion([ego], [np.array([0.7])], [np.eye(4)])


# ------------------------------------------------------------------------------- empty inputs


def test_empty_cases() -> None:
    head = DetectionHead()
    empty = make_p4(np.zeros((0, 3), np.int64), batch_size=2)
    out = head(empty)
    assert out.cls.shape == (0, 2) and out.anchors.shape == (0, 2, 7)
    total, terms = head.loss(out, [np.zeros((0, 7)), np.ones((1, 7))])
    assert float(total.detach()) == 0.0
    total.backward()  # reaches no parameter, but must not fail
    assert [len(d) for d in head.eval().decode(out)] == [0, 0]
    # sites but no GT boxes: only sampled negatives, positive terms exactly 0
    head.train()
    p4, _ = scene_cells()
    out = head(p4)
    total, terms = head.loss(out, [np.zeros((0, 7)), np.zeros((0, 7))])
    assert (
        torch.isfinite(total)
        and float(terms["cls"].detach()) > 0
        and float(terms["reg"].detach()) == 0.0
    )
    total.backward()
    # late fusion of nothing
    assert len(late_fusion([], [], [])) == 0
    none = late_fusion([np.zeros((0, 7))], [np.zeros(0)], [np.eye(4)])
    assert none.boxes.shape == (0, 7) and none.source.dtype == np.int64


def test_one_and_two_threads_agree() -> None:
    p4, _ = scene_cells()
    head = DetectionHead().double().eval()
    p4 = p4.replace_features(p4.features.double())
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = head(p4)
        torch.set_num_threads(2)
        two = head(p4)
    finally:
        torch.set_num_threads(before)
    torch.testing.assert_close(one.cls, two.cls, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(one.reg, two.reg, rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------------------------- config


def test_config_validation_and_from_dict() -> None:
    cfg = DetHeadConfig()
    assert cfg.num_anchors == 2 and cfg.anchor_yaws == (0.0, pytest.approx(math.pi / 2))
    assert DetHeadConfig.v2v4real().anchor_size == (3.90, 1.60, 1.56)
    got = DetHeadConfig.from_dict({"anchor_size": [3.9, 1.6, 1.56], "nms_iou": 0.01})
    assert got.anchor_size == (3.9, 1.6, 1.56) and got.nms_iou == 0.01
    with pytest.raises(ConfigError, match="unknown detection head keys"):
        DetHeadConfig.from_dict({"anchor_sizes": [1, 2, 3]}, source="det.yaml")
    bad: dict[str, Any]
    for bad in (
        {"pos_iou": 0.1, "neg_iou": 0.2},
        {"anchor_size": (4.0, 0.0, 1.0)},
        {"best_anchor_min_iou": 0.0},
        {"num_negatives": 0},
        {"size_range": (3.0, 1.0)},
        {"cls_prior": 1.0},
    ):
        with pytest.raises(ConfigError):
            DetHeadConfig(**bad)
    with pytest.raises(ValueError, match="P4 channels"):
        DetectionHead()(make_p4([(0, 1, 1)], channels=8))
