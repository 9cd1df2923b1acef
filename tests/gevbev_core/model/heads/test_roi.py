"""Stage two: residual encoding, RoI/keypoint pairs and the RoI grid against loop references,
rigid-motion invariance, refinement behaviour and that training improves the boxes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gevbev_core.boxes.ops import boxes_iou_bev
from gevbev_core.errors import ConfigError
from gevbev_core.model.gevbev import ModelConfig
from gevbev_core.model.heads.det import DetHeadConfig
from gevbev_core.model.heads.keypoints import Keypoints, keypoint_rows
from gevbev_core.model.heads.roi import (
    RoiHead,
    RoiHeadConfig,
    decode_residuals,
    encode_residuals,
    roi_keypoint_pairs,
    thin_pairs,
)

CAR = (4.41, 1.98, 1.64)


def random_boxes(rng: np.random.Generator, n: int) -> np.ndarray:
    b = np.zeros((n, 7))
    b[:, :2] = rng.uniform(-20, 20, (n, 2))
    b[:, 2] = rng.uniform(-1.5, -0.5, n)
    b[:, 3:6] = np.array(CAR) * rng.uniform(0.8, 1.2, (n, 3))
    b[:, 6] = rng.uniform(-math.pi, math.pi, n)
    return b


def surface_points(box: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Points on the sides and top of a box (what a LiDAR sees of a car)."""
    local = rng.uniform(-0.5, 0.5, (n, 3)) * box[3:6]
    side = rng.integers(0, 3, n)
    local[side == 0, 0] = np.sign(local[side == 0, 0]) * box[3] / 2
    local[side == 1, 1] = np.sign(local[side == 1, 1]) * box[4] / 2
    local[side == 2, 2] = box[5] / 2
    c, s = math.cos(box[6]), math.sin(box[6])
    world = local.copy()
    world[:, 0] = c * local[:, 0] - s * local[:, 1] + box[0]
    world[:, 1] = s * local[:, 0] + c * local[:, 1] + box[1]
    world[:, 2] += box[2]
    return world


def jitter(boxes: np.ndarray, rng: np.random.Generator, xy: float = 0.5) -> np.ndarray:
    j = boxes.copy()
    j[:, :2] += rng.normal(0, xy, (len(j), 2))
    j[:, 3:6] *= np.exp(rng.normal(0, 0.08, (len(j), 3)))
    j[:, 6] += rng.normal(0, 0.12, len(j))
    return j


# ------------------------------------------------------------------------ residual encoding


def test_residuals_round_trip() -> None:
    rng = np.random.default_rng(0)
    rois = torch.from_numpy(random_boxes(rng, 200))
    gt = rois.clone()
    gt[:, :2] += torch.from_numpy(rng.normal(0, 1.0, (200, 2)))
    gt[:, 3:6] *= torch.from_numpy(np.exp(rng.normal(0, 0.2, (200, 3))))
    gt[:, 6] += torch.from_numpy(rng.uniform(-1.4, 1.4, 200))
    back = decode_residuals(encode_residuals(gt, rois), rois)
    assert torch.allclose(back[:, :6], gt[:, :6], atol=1e-9)
    dyaw = torch.remainder(back[:, 6] - gt[:, 6] + math.pi, 2 * math.pi) - math.pi
    assert torch.allclose(dyaw, torch.zeros(200, dtype=dyaw.dtype), atol=1e-9)


def test_residual_location_is_in_the_roi_frame_and_yaw_is_half_wrapped() -> None:
    roi = torch.tensor([[10.0, 5.0, -1.0, 4.0, 3.0, 2.0, math.pi / 2]], dtype=torch.float64)
    gt = torch.tensor([[10.0, 10.0, -1.0, 4.0, 3.0, 2.0, 1.5 * math.pi]], dtype=torch.float64)
    res = encode_residuals(gt, roi)[0]
    # 5 m along the RoI's heading (+y in the world), over the 5 m diagonal -> dx' = 1.
    assert res[0].item() == pytest.approx(1.0)
    assert res[1].item() == pytest.approx(0.0, abs=1e-12)
    assert res[6].item() == pytest.approx(0.0, abs=1e-12)  # a 180-degree turn is no change


# --------------------------------------------------------------------------- pairs, thinning


def test_pairs_match_a_loop_reference() -> None:
    rng = np.random.default_rng(1)
    rois = random_boxes(rng, 12)
    roi_batch = rng.integers(0, 3, 12)
    xyz = np.concatenate([surface_points(b, 40, rng) for b in rois])
    xyz = np.concatenate([xyz, rng.uniform(-25, 25, (300, 3))])
    batch = rng.integers(0, 3, len(xyz))
    margin = 0.5
    pr, pk = roi_keypoint_pairs(rois, roi_batch, xyz, batch, margin)
    expected = set()
    for r, box in enumerate(rois):
        c, s = math.cos(box[6]), math.sin(box[6])
        for k, p in enumerate(xyz):
            if batch[k] != roi_batch[r]:
                continue
            dx, dy = p[0] - box[0], p[1] - box[1]
            lx, ly, lz = c * dx + s * dy, -s * dx + c * dy, p[2] - box[2]
            if (
                abs(lx) <= box[3] / 2 + margin
                and abs(ly) <= box[4] / 2 + margin
                and abs(lz) <= box[5] / 2 + margin
            ):
                expected.add((r, k))
    assert set(zip(pr.tolist(), pk.tolist(), strict=True)) == expected
    assert np.all(np.diff(pr) >= 0)


@pytest.mark.parametrize("random", [False, True])
def test_thin_pairs_caps_each_roi(random: bool) -> None:
    pair_roi = np.repeat(np.arange(5), [0 + 3, 10, 1, 25, 7])
    rng = np.random.default_rng(2) if random else None
    keep = thin_pairs(pair_roi, 6, rng)
    counts = np.bincount(pair_roi[keep], minlength=5)
    assert counts.tolist() == [3, 6, 1, 6, 6]
    assert np.all(np.diff(keep) > 0)
    if not random:
        # Evenly spaced: the 25-pair RoI keeps ranks spread over its whole range.
        ranks = keep[pair_roi[keep] == 3] - np.flatnonzero(pair_roi == 3)[0]
        assert ranks[0] == 0 and ranks[-1] >= 20
        assert np.array_equal(keep, thin_pairs(pair_roi, 6, None))


def test_keypoint_rows_real_points_inside_enlarged_boxes_and_capped() -> None:
    rng = np.random.default_rng(3)
    box = np.array([[0.0, 0.0, -1.0, *CAR, 0.3]])
    xyz = np.concatenate([surface_points(box[0], 500, rng), rng.uniform(-30, 30, (500, 3))])
    real = rng.random(len(xyz)) > 0.2
    rows = keypoint_rows(xyz, real, box, margin=0.5, max_keypoints=10_000)
    pairs_r, pairs_k = roi_keypoint_pairs(
        box, np.zeros(1, np.int64), xyz, np.zeros(1000, np.int64), 0.5
    )
    assert set(rows.tolist()) == {k for k in pairs_k.tolist() if real[k]}
    capped = keypoint_rows(xyz, real, box, margin=0.5, max_keypoints=50)
    assert len(capped) == 50 and set(capped.tolist()) <= set(rows.tolist())
    assert len(keypoint_rows(xyz, real, np.zeros((0, 7)), margin=0.5, max_keypoints=50)) == 0
    assert len(pairs_r) == len(pairs_k)


def test_keypoint_rows_equal_the_brute_force_test_for_many_boxes() -> None:
    from gevbev_core.boxes.ops import points_in_any_box
    from gevbev_core.model.heads.keypoints import enlarge_boxes

    rng = np.random.default_rng(8)
    boxes = random_boxes(rng, 12)
    xyz = np.concatenate(
        [rng.uniform(-25, 25, (20_000, 3)) * [1, 1, 0.1]]
        + [surface_points(b, 200, rng) for b in boxes]
    )
    real = rng.random(len(xyz)) > 0.1
    rows = keypoint_rows(xyz, real, boxes, margin=0.5, max_keypoints=100_000)
    brute = np.flatnonzero(real & points_in_any_box(xyz, enlarge_boxes(boxes, 0.5)))
    np.testing.assert_array_equal(rows, brute)
    assert len(brute) > 2000


def test_keypoints_transform_and_concat() -> None:
    k = Keypoints(np.array([[1.0, 0.0, 0.5]], np.float32), np.ones((1, 4), np.float32), "a")
    t = np.eye(4)
    t[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
    t[:3, 3] = [10.0, 0.0, 0.0]
    moved = k.transformed(t, "b")
    assert moved.xyz.tolist() == [[10.0, 1.0, 0.5]] and moved.frame_id == "b"
    both = Keypoints.concat([moved, Keypoints.empty("b", 4)], "b", 4)
    assert len(both) == 1 and both.channels == 4
    with pytest.raises(ValueError, match="expected 'b'"):
        Keypoints.concat([k], "b", 4)
    with pytest.raises(ValueError, match="features"):
        Keypoints(np.zeros((2, 3), np.float32), np.zeros((3, 4), np.float32), "a")


# ---------------------------------------------------------------------- the RoI grid itself


def reference_forward(head: RoiHead, rois: np.ndarray, xyz: np.ndarray, feats: np.ndarray):
    """Paper Eq. voxelize3 + voxelize2 (+ the cell embedding) + softmax-weighted voxel
    average, with loops."""
    cfg, g = head.config, head.config.grid_size
    ious, regs = [], []
    with torch.no_grad():
        for box in rois:
            c, s = math.cos(box[6]), math.sin(box[6])
            ext = box[3:6] + 2 * cfg.roi_margin
            voxels: dict[tuple[int, int, int], list[tuple[np.ndarray, int]]] = {}
            for k, p in enumerate(xyz):
                dx, dy = p[0] - box[0], p[1] - box[1]
                local = np.array([c * dx + s * dy, -s * dx + c * dy, p[2] - box[2]])
                if np.any(np.abs(local) > ext / 2):
                    continue
                u = np.clip(local / ext + 0.5, 0.0, 1.0 - 1e-6)
                cell = tuple(int(v) for v in np.floor(u * g))
                voxels.setdefault(cell, []).append((local, k))
            n_k = sum(len(v) for v in voxels.values())
            fv, wv = [], []
            for cell, members in voxels.items():
                mean = np.mean([m[0] for m in members], axis=0)
                rows = []
                for local, k in members:
                    off = (local - mean) / (ext / g)
                    centre = (np.array(cell) + 0.5) / g - 0.5
                    pos = head.pos_mlp(torch.tensor(np.r_[off, centre], dtype=torch.float32))
                    f = head.point_mlp(torch.cat([torch.from_numpy(feats[k]), pos]))
                    rows.append(f)
                idx = (cell[0] * g + cell[1]) * g + cell[2]
                f_v = torch.stack(rows).mean(0) + head.cell_embedding.weight[idx]
                fv.append(f_v)
                wv.append(head.weight_mlp(f_v))
            if fv:
                w = torch.softmax(torch.cat(wv), 0)
                agg = (w[:, None] * torch.stack(fv)).sum(0)
            else:
                agg = torch.zeros(cfg.hidden)
            extra = torch.tensor([math.log1p(n_k) / 5.0, len(voxels) / g**3])
            x = torch.cat([agg, extra])
            ious.append(head.iou_head(x).item())
            regs.append(head.reg_head(x).numpy())
    return np.array(ious), np.array(regs)


def test_forward_matches_the_loop_reference() -> None:
    torch.manual_seed(0)
    rng = np.random.default_rng(4)
    head = RoiHead(RoiHeadConfig(keypoint_channels=8, hidden=16, pos_channels=8)).eval()
    for p in head.reg_head.parameters():
        torch.nn.init.normal_(p, std=0.3)  # not the near-zero init: compare real outputs
    gt = random_boxes(rng, 3)
    rois = np.concatenate([jitter(gt, rng), [[80.0, 80.0, -1.0, *CAR, 0.0]]])  # last: empty
    xyz = np.concatenate([surface_points(b, 60, rng) for b in gt]).astype(np.float32)
    feats = rng.normal(size=(len(xyz), 8)).astype(np.float32)
    out = head(
        torch.from_numpy(rois).float(),
        torch.zeros(len(rois), dtype=torch.int64),
        torch.from_numpy(xyz),
        torch.from_numpy(feats),
        torch.zeros(len(xyz), dtype=torch.int64),
    )
    ref_iou, ref_reg = reference_forward(head, rois, xyz, feats)
    assert out.num_keypoints[-1].item() == 0 and out.num_keypoints[:3].min().item() > 20
    np.testing.assert_allclose(out.iou.detach().numpy(), ref_iou, atol=2e-5)
    np.testing.assert_allclose(out.reg.detach().numpy(), ref_reg, atol=2e-5)


def test_outputs_do_not_depend_on_the_frame() -> None:
    """A rigid motion about z of RoIs and keypoints together changes nothing (canonical
    box frame): the ego's refinement does not depend on where the object is."""
    torch.manual_seed(1)
    rng = np.random.default_rng(5)
    head = RoiHead(RoiHeadConfig(keypoint_channels=8, hidden=16)).eval()
    gt = random_boxes(rng, 4)
    rois = jitter(gt, rng)
    xyz = np.concatenate([surface_points(b, 50, rng) for b in gt])
    feats = torch.from_numpy(rng.normal(size=(len(xyz), 8)).astype(np.float32))
    yaw = 0.7
    t = np.eye(4)
    t[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    t[:3, 3] = [30.0, -12.0, 0.0]
    moved_xyz = xyz @ t[:3, :3].T + t[:3, 3]
    moved_rois = rois.copy()
    moved_rois[:, :3] = rois[:, :3] @ t[:3, :3].T + t[:3, 3]
    moved_rois[:, 6] += yaw

    def run(r: np.ndarray, p: np.ndarray):  # float64 coordinates: no rounding differences
        return head(
            torch.from_numpy(r),
            torch.zeros(len(r), dtype=torch.int64),
            torch.from_numpy(p),
            feats.double(),
            torch.zeros(len(p), dtype=torch.int64),
        )

    head.double()
    a, b = run(rois, xyz), run(moved_rois, moved_xyz)
    assert torch.equal(a.num_keypoints, b.num_keypoints)
    assert torch.allclose(a.iou, b.iou, atol=1e-6)
    assert torch.allclose(a.reg, b.reg, atol=1e-6)


# ---------------------------------------------------------------------- refine, training


def test_refine_keeps_boxes_without_keypoints_and_checks_channels() -> None:
    head = RoiHead(RoiHeadConfig(keypoint_channels=8, hidden=16)).eval()
    boxes = np.array([[0.0, 0.0, -1.0, *CAR, 0.0], [40.0, 0.0, -1.0, *CAR, 1.0]])
    scores = np.array([0.9, 0.6])
    empty = Keypoints.empty("ego", 8)
    out = head.refine(boxes, scores, empty)
    assert np.array_equal(out.boxes, boxes) and np.array_equal(out.scores, scores)
    assert not out.refined.any()
    assert len(head.refine(np.zeros((0, 7)), np.zeros(0), empty)) == 0
    with pytest.raises(ValueError, match="expects 8"):
        head.refine(boxes, scores, Keypoints.empty("ego", 4))


def synthetic_batch(rng: np.random.Generator, n: int = 6):
    gt = random_boxes(rng, n)
    xyz = np.concatenate([surface_points(b, 80, rng) for b in gt]).astype(np.float32)
    # Keypoint features that say nothing about geometry: the head must use coordinates.
    p0 = rng.normal(size=(len(xyz), 64)).astype(np.float32)
    rois = jitter(np.repeat(gt, 3, axis=0), rng)
    return gt, xyz, p0, rois


def test_training_makes_refined_boxes_better_than_the_rois() -> None:
    torch.manual_seed(0)
    rng = np.random.default_rng(6)
    # nms_iou 1: keep every refined box, so all RoIs are compared before / after.
    cfg = RoiHeadConfig(hidden=32, keypoint_channels=16, score="iou", nms_iou=1.0)
    head = RoiHead(cfg)
    opt = torch.optim.AdamW(head.parameters(), lr=3e-3)
    first = last = None
    for step in range(400):
        gt, xyz, p0, rois = synthetic_batch(rng)
        roi_t = torch.from_numpy(rois).float()
        zeros_r = torch.zeros(len(rois), dtype=torch.int64)
        feats = head.keypoint_features(torch.from_numpy(p0))
        out = head(
            roi_t,
            zeros_r,
            torch.from_numpy(xyz),
            feats,
            torch.zeros(len(xyz), dtype=torch.int64),
            rng=rng,
        )
        loss, _ = head.loss(out, roi_t, zeros_r, [gt])
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = float(loss.detach()) if step == 0 else first
        last = float(loss.detach())
    assert last is not None and first is not None and last < 0.3 * first
    head.eval()
    gains, iou_err = [], []
    for _ in range(5):
        gt, xyz, p0, rois = synthetic_batch(rng)
        with torch.no_grad():
            feats = head.keypoint_features(torch.from_numpy(p0)).numpy()
        kp = Keypoints(xyz, feats, "ego")
        before = boxes_iou_bev(rois, gt).max(1)
        refined = head.refine(rois, np.full(len(rois), 0.9), kp)
        after = boxes_iou_bev(refined.boxes, gt).max(1)
        gains.append(after.mean() - before.mean())
        iou_err.append(np.abs(refined.scores - after).mean())
    assert np.mean(gains) > 0.05, gains  # refinement moves boxes onto the objects
    assert np.mean(iou_err) < 0.2, iou_err  # the IoU head knows roughly how good a box is


def test_model_config_round_trip_and_predict_gives_keypoints() -> None:
    from gevbev_core.model.gevbev import GevBEV
    from gevbev_core.model.sparse.voxelize import PointBatch

    cfg = ModelConfig(
        det_head=DetHeadConfig(score_threshold=0.0),  # untrained: every anchor proposes
        roi_head=RoiHeadConfig(max_keypoints=100),
    )
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert ModelConfig.from_dict(ModelConfig().to_dict()).roi_head is None
    with pytest.raises(ConfigError, match="unknown RoI head keys"):
        RoiHeadConfig.from_dict({"grid": 6})
    torch.manual_seed(0)
    model = GevBEV(cfg).eval()
    rng = np.random.default_rng(7)
    box = np.array([8.0, 2.0, -1.0, *CAR, 0.4])
    xyz = np.concatenate(
        [
            surface_points(box, 400, rng),
            rng.uniform(-20, 20, (400, 3)) * [1, 1, 0.05] - [0, 0, 1.7],
        ]
    )
    inten = np.full(len(xyz), 0.5, np.float32)
    inten[-50:] = -1.0  # free-space points are never keypoints
    points = PointBatch(
        torch.from_numpy(xyz.astype(np.float32)),
        torch.from_numpy(inten),
        torch.zeros(len(xyz), dtype=torch.int64),
        1,
    )
    (pred,) = model.predict(points, ["cav/lidar"])
    kp = pred.keypoints
    assert kp is not None and kp.frame_id == "cav/lidar" and kp.channels == 32
    assert 0 < len(kp) <= 100
    free = {tuple(p) for p in xyz[-50:].astype(np.float32).tolist()}
    assert not free & {tuple(p) for p in kp.xyz.tolist()}
