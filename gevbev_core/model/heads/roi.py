"""Stage two (paper BoxReg S2): fused proposals refined with the CAVs' keypoints on a 6x6x6
canonical RoI grid (paper Eq. voxelize3), weighted voxel aggregation, IoU and residual heads."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import Tensor, nn

from gevbev_core.boxes.ops import boxes_iou_bev, nms_bev, points_in_boxes
from gevbev_core.errors import ConfigError
from gevbev_core.model.heads.keypoints import Keypoints, enlarge_boxes

__all__ = [
    "RefinedBoxes",
    "RoiHead",
    "RoiHeadConfig",
    "RoiOutput",
    "decode_residuals",
    "encode_residuals",
    "roi_keypoint_pairs",
    "thin_pairs",
]

F64 = NDArray[np.float64]
ScoreMode = Literal["iou", "product", "stage_one"]
SCORE_MODES: tuple[ScoreMode, ...] = ("iou", "product", "stage_one")
#: Extra per-RoI inputs of the IoU and residual heads: log keypoint count, voxel occupancy.
_EXTRA = 2


@dataclass(frozen=True, kw_only=True)
class RoiHeadConfig:
    """Stage two; FPV-RCNN reference values where method.md gives them.

    - point_channels: width of the backbone's per-point features P0 (64); keypoint_channels:
      width C of the learned keypoint feature a CAV shares (32); max_keypoints per CAV (4096);
      keypoint_margin (m): points this far outside a proposal still count as inside it.
    - grid_size: the canonical RoI grid (6 -> 6x6x6); roi_margin (m): the grid covers the box
      enlarged by this on every side.
    - pos_channels / hidden: widths of the positional-encoding mlp and of the voxel features.
    - reg_iou: RoIs whose BEV IoU with a GT box exceeds this train the residual head (0.1).
    - score: the refined box's score: "iou" = predicted IoU, "product" = sqrt(stage-one score
      x predicted IoU), "stage_one" = unchanged. nms_iou: BEV NMS after refinement.
    - jitter_*: training RoIs added around each GT box (count, xy sigma m, log-size sigma, yaw
      sigma deg) besides the fused proposals; max_rois per sample.
    - max_pairs_per_roi: a RoI reads at most this many of its keypoints (evenly spaced; random
      in training); its keypoint-count input still counts all of them.
    """

    point_channels: int = 64
    keypoint_channels: int = 32
    max_keypoints: int = 4096
    keypoint_margin: float = 0.5
    grid_size: int = 6
    roi_margin: float = 0.5
    pos_channels: int = 16
    hidden: int = 64
    reg_iou: float = 0.1
    w_iou: float = 1.0
    w_reg: float = 1.0
    smooth_l1_beta: float = 1.0 / 9.0
    score: ScoreMode = "product"
    nms_iou: float = 0.15
    jitter_per_gt: int = 4
    jitter_xy: float = 0.5
    jitter_size: float = 0.1
    jitter_yaw_deg: float = 10.0
    max_rois: int = 128
    max_pairs_per_roi: int = 256
    bn_momentum: float = 0.1

    def __post_init__(self) -> None:
        for name in ("point_channels", "keypoint_channels", "grid_size", "pos_channels"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) > 0):
                raise ConfigError(f"RoiHeadConfig.{name} must be a positive int")
        if self.hidden < 2 or self.max_rois < 1 or self.max_keypoints < 0:
            raise ConfigError("RoiHeadConfig: need hidden >= 2, max_rois >= 1, max_keypoints >= 0")
        if self.keypoint_margin < 0 or self.roi_margin < 0 or not 0 <= self.reg_iou < 1:
            raise ConfigError("RoiHeadConfig: margins must be >= 0 and reg_iou in [0, 1)")
        if self.score not in SCORE_MODES:
            raise ConfigError(f"RoiHeadConfig.score must be one of {SCORE_MODES}")

    @staticmethod
    def from_dict(data: Mapping[str, Any], *, source: str = "<dict>") -> RoiHeadConfig:
        known = {f.name for f in dataclasses.fields(RoiHeadConfig)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"{source}: unknown RoI head keys {unknown}; known {sorted(known)}")
        return RoiHeadConfig(**dict(data))


# ------------------------------------------------------------------------ residual encoding


def _wrap_half(a: Tensor) -> Tensor:
    # Into [-pi/2, pi/2): a box and its 180-degree turn have the same footprint.
    return torch.remainder(a + math.pi / 2, math.pi) - math.pi / 2


def encode_residuals(boxes: Tensor, rois: Tensor) -> Tensor:
    """Residuals [..., 7] of boxes [..., 7] against RoIs [..., 7], in the RoI's canonical
    frame: [dx' / d, dy' / d, dz / h, log(l / l_r), log(w / w_r), log(h / h_r), dyaw] with
    (dx', dy') the centre offset rotated by -yaw_r, d the RoI's BEV diagonal and dyaw the yaw
    difference wrapped to [-pi/2, pi/2) (the RoI keeps its direction)."""
    c, s = torch.cos(rois[..., 6]), torch.sin(rois[..., 6])
    dx, dy = boxes[..., 0] - rois[..., 0], boxes[..., 1] - rois[..., 1]
    d = torch.sqrt(rois[..., 3] ** 2 + rois[..., 4] ** 2)
    return torch.stack(
        [
            (c * dx + s * dy) / d,
            (-s * dx + c * dy) / d,
            (boxes[..., 2] - rois[..., 2]) / rois[..., 5],
            torch.log(boxes[..., 3] / rois[..., 3]),
            torch.log(boxes[..., 4] / rois[..., 4]),
            torch.log(boxes[..., 5] / rois[..., 5]),
            _wrap_half(boxes[..., 6] - rois[..., 6]),
        ],
        dim=-1,
    )


def decode_residuals(res: Tensor, rois: Tensor) -> Tensor:
    """Boxes [..., 7] (yaw in [-pi, pi)) from residuals [..., 7] (encode_residuals layout)."""
    c, s = torch.cos(rois[..., 6]), torch.sin(rois[..., 6])
    d = torch.sqrt(rois[..., 3] ** 2 + rois[..., 4] ** 2)
    lx, ly = res[..., 0] * d, res[..., 1] * d
    yaw = torch.remainder(rois[..., 6] + res[..., 6] + math.pi, 2 * math.pi) - math.pi
    return torch.stack(
        [
            rois[..., 0] + c * lx - s * ly,
            rois[..., 1] + s * lx + c * ly,
            rois[..., 2] + res[..., 2] * rois[..., 5],
            rois[..., 3] * torch.exp(res[..., 3]),
            rois[..., 4] * torch.exp(res[..., 4]),
            rois[..., 5] * torch.exp(res[..., 5]),
            yaw,
        ],
        dim=-1,
    )


# ------------------------------------------------------------------------------- the head


def roi_keypoint_pairs(
    rois: F64,
    roi_batch: NDArray[np.int64],
    xyz: NDArray[np.floating],
    batch: NDArray[np.int64],
    margin: float,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(roi, keypoint) index pairs int64[P] each: keypoint inside the RoI enlarged by `margin`
    on every side, same sample only; sorted by RoI, then keypoint."""
    r_out, k_out = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    for b in np.unique(roi_batch):
        r_idx = np.flatnonzero(roi_batch == b)
        k_idx = np.flatnonzero(batch == b)
        if len(k_idx) == 0:
            continue
        inside = points_in_boxes(xyz[k_idx], enlarge_boxes(rois[r_idx], margin))
        r, k = np.nonzero(inside.T)
        r_out.append(r_idx[r])
        k_out.append(k_idx[k])
    pr, pk = np.concatenate(r_out), np.concatenate(k_out)
    order = np.lexsort((pk, pr))
    return pr[order], pk[order]


def thin_pairs(
    pair_roi: NDArray[np.int64], cap: int, rng: np.random.Generator | None
) -> NDArray[np.int64]:
    """Indices (increasing) of the pairs kept when each RoI keeps at most `cap` of its pairs
    (pair_roi int64[P] sorted): evenly spaced ones, or a random subset when rng is given."""
    p = len(pair_roi)
    if p == 0:
        return np.zeros(0, np.int64)
    starts = np.flatnonzero(np.r_[True, pair_roi[1:] != pair_roi[:-1]])
    counts = np.diff(np.r_[starts, p])
    first = np.repeat(starts, counts)
    n = np.repeat(counts, counts)
    if rng is None:
        rank = np.arange(p) - first
        keep = (n <= cap) | ((rank * cap) // n != ((rank - 1) * cap) // n)
    else:
        # A random order inside each RoI (sort by RoI, then a random key); keep the first cap.
        perm = np.lexsort((rng.random(p), pair_roi))
        rank = np.empty(p, np.int64)
        rank[perm] = np.arange(p) - first
        keep = rank < cap
    return np.flatnonzero(keep).astype(np.int64)


@dataclass(frozen=True, eq=False)
class RoiOutput:
    """Per RoI (R): iou float[R] predicted BEV IoU with the object (raw), reg float[R, 7]
    residuals (encode_residuals layout), num_keypoints int64[R] keypoints in its grid."""

    iou: Tensor
    reg: Tensor
    num_keypoints: Tensor


@dataclass(frozen=True)
class RefinedBoxes:
    """Stage-two boxes, ego frame: boxes float64[K, 7], scores float64[K] (highest first),
    refined bool[K] (False: no keypoint fell in the box's grid, the stage-one box is kept)."""

    boxes: F64
    scores: F64
    refined: NDArray[np.bool_]

    def __len__(self) -> int:
        return int(self.boxes.shape[0])


def _mlp(sizes: Sequence[int], *, last_act: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or last_act:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


def _scatter_mean(values: Tensor, index: Tensor, n: int) -> Tensor:
    out = values.new_zeros((n, values.shape[1])).index_add_(0, index, values)
    count = values.new_zeros(n).index_add_(0, index, values.new_ones(len(index)))
    return out / count.clamp(min=1.0)[:, None]


class RoiHead(nn.Module):
    """Keypoint features at the CAVs and the RoI head at the ego.

    keypoint_features(p0 float[Q, point_channels]) -> float[Q, keypoint_channels]: what a CAV
    shares for its keypoints (keypoint_rows picks them). forward(rois, roi_batch, xyz,
    features, batch) -> RoiOutput: per RoI, its keypoints in the canonical box frame are
    voxelized on the grid_size^3 grid (paper Eq. voxelize3: f~ = mlp([f, mlp(offset to the
    voxel's mean keypoint)]), averaged per voxel as Eq. voxelize2), the voxels averaged with
    learned softmax weights, and the IoU and residual heads read the result. Eq. voxelize3
    only sees offsets inside a voxel, so the weighted average would not know where in the box
    a voxel lies: the positional mlp also gets the voxel's canonical centre (our addition), and
    the heads get the RoI's log keypoint count and voxel occupancy.
    """

    def __init__(self, config: RoiHeadConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config if config is not None else RoiHeadConfig()
        c, p, h = cfg.keypoint_channels, cfg.pos_channels, cfg.hidden
        self.keypoint_proj = nn.Sequential(
            nn.Linear(cfg.point_channels, c, bias=False),
            nn.BatchNorm1d(c, momentum=cfg.bn_momentum),
            nn.ReLU(inplace=True),
        )
        self.pos_mlp = _mlp([6, p, p], last_act=True)
        self.point_mlp = _mlp([c + p, h, h], last_act=True)
        self.cell_embedding = nn.Embedding(cfg.grid_size**3, h)
        nn.init.normal_(self.cell_embedding.weight, std=0.1)
        self.weight_mlp = _mlp([h, h // 2, 1], last_act=False)
        self.iou_head = _mlp([h + _EXTRA, h, 1], last_act=False)
        self.reg_head = _mlp([h + _EXTRA, h, 7], last_act=False)
        last = self.reg_head[-1]
        assert isinstance(last, nn.Linear)
        nn.init.normal_(last.weight, std=1e-3)
        nn.init.zeros_(last.bias)

    def keypoint_features(self, p0: Tensor) -> Tensor:
        """Float[Q, keypoint_channels]: the learned features of keypoints with P0 float[Q, 64]."""
        if p0.shape[0] == 0:
            return p0.new_zeros((0, self.config.keypoint_channels))
        n = p0.shape[0]
        # BatchNorm needs 2 rows in training: a single keypoint is duplicated.
        out: Tensor = self.keypoint_proj(p0.expand(2, -1) if n == 1 and self.training else p0)
        return out[:n]

    def forward(
        self,
        rois: Tensor,
        roi_batch: Tensor,
        xyz: Tensor,
        features: Tensor,
        batch: Tensor,
        *,
        rng: np.random.Generator | None = None,
    ) -> RoiOutput:
        """rois float[R, 7], roi_batch int64[R]; keypoints xyz float[K, 3], features float[K, C],
        batch int64[K] (one frame -> zeros), all in the same (ego) frame. rng: random thinning
        of RoIs with more than max_pairs_per_roi keypoints (training), else evenly spaced."""
        cfg, g = self.config, self.config.grid_size
        r_n, h = rois.shape[0], cfg.hidden
        pr, pk = roi_keypoint_pairs(
            rois.detach().cpu().double().numpy(),
            roi_batch.cpu().numpy(),
            xyz.detach().cpu().double().numpy(),
            batch.cpu().numpy(),
            cfg.roi_margin,
        )
        dev = rois.device
        n_k = torch.from_numpy(np.bincount(pr, minlength=r_n)).to(dev)
        keep = thin_pairs(pr, cfg.max_pairs_per_roi, rng)
        pr_t, pk_t = torch.from_numpy(pr[keep]).to(dev), torch.from_numpy(pk[keep]).to(dev)
        rp = rois.index_select(0, pr_t)
        d = xyz.index_select(0, pk_t) - rp[:, :3]
        c, s = torch.cos(rp[:, 6]), torch.sin(rp[:, 6])
        local = torch.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
        extent = rp[:, 3:6] + 2.0 * cfg.roi_margin
        u = (local / extent + 0.5).clamp(0.0, 1.0 - 1e-6)
        cell = torch.floor(u * g).to(torch.int64)
        vid = pr_t * g**3 + cell[:, 0] * g * g + cell[:, 1] * g + cell[:, 2]
        uniq, inv = torch.unique(vid, return_inverse=True)
        n_vox = len(uniq)
        mean = _scatter_mean(local, inv, n_vox)
        offset = (local - mean.index_select(0, inv)) / (extent / g)
        centre = (cell.to(local.dtype) + 0.5) / g - 0.5
        pos = self.pos_mlp(torch.cat([offset, centre], 1))
        f = self.point_mlp(torch.cat([features.index_select(0, pk_t), pos], 1))
        vox_roi = torch.div(uniq, g**3, rounding_mode="floor")
        # Eq. voxelize2 (mean per voxel), plus a learned embedding of the voxel's grid cell.
        fv = _scatter_mean(f, inv, n_vox) + self.cell_embedding(uniq - vox_roi * g**3)
        w = self.weight_mlp(fv).squeeze(1)
        w_max = w.new_full((r_n,), -torch.inf).scatter_reduce(0, vox_roi, w, "amax")
        ew = torch.exp(w - w_max.index_select(0, vox_roi))
        den = ew.new_zeros(r_n).index_add_(0, vox_roi, ew)
        agg = fv.new_zeros((r_n, h)).index_add_(0, vox_roi, ew[:, None] * fv)
        agg = agg / den.clamp(min=1e-12)[:, None]
        n_v = torch.bincount(vox_roi, minlength=r_n)
        extra = torch.stack(
            [torch.log1p(n_k.to(agg.dtype)) / 5.0, n_v.to(agg.dtype) / float(g**3)], 1
        )
        x = torch.cat([agg, extra], 1)
        return RoiOutput(self.iou_head(x).squeeze(1), self.reg_head(x), n_k)

    # ------------------------------------------------------------------------------ training

    def loss(
        self, out: RoiOutput, rois: Tensor, roi_batch: Tensor, gt_boxes: Sequence[F64]
    ) -> tuple[Tensor, dict[str, float]]:
        """Smooth-L1 of the predicted IoU against the RoI's best BEV IoU with a GT box of its
        sample, and of the residuals for RoIs above reg_iou; RoIs without keypoints are not
        trained on. Returns (total, {"iou", "reg", "rois", "positives"})."""
        cfg = self.config
        rois_np = rois.detach().cpu().double().numpy()
        rb = roi_batch.cpu().numpy()
        best = np.zeros(len(rois_np))
        match = np.zeros((len(rois_np), 7))
        for b in np.unique(rb):
            i = np.flatnonzero(rb == b)
            gt = np.asarray(gt_boxes[int(b)], np.float64).reshape(-1, 7)
            if len(gt) == 0:
                continue
            iou = boxes_iou_bev(rois_np[i], gt)
            j = iou.argmax(1)
            best[i], match[i] = iou[np.arange(len(i)), j], gt[j]
        dev, dt = rois.device, out.iou.dtype
        best_t = torch.from_numpy(best).to(dev, dt)
        cared = out.num_keypoints > 0
        pos = cared & (best_t > cfg.reg_iou)
        zero = (out.iou.sum() + out.reg.sum()) * 0.0
        beta = cfg.smooth_l1_beta
        l_iou = F.smooth_l1_loss(out.iou[cared], best_t[cared], beta=beta) if cared.any() else zero
        if pos.any():
            gt_t = torch.from_numpy(match).to(dev, rois.dtype)[pos]
            target = encode_residuals(gt_t, rois[pos].detach())
            l_reg = F.smooth_l1_loss(out.reg[pos], target, beta=beta)
        else:
            l_reg = zero
        total = cfg.w_iou * l_iou + cfg.w_reg * l_reg + zero
        return total, {
            "iou": float(l_iou.detach()),
            "reg": float(l_reg.detach()),
            "rois": float(cared.sum()),
            "positives": float(pos.sum()),
        }

    # ----------------------------------------------------------------------------- inference

    @torch.no_grad()
    def refine(
        self, boxes: NDArray[np.floating], scores: NDArray[np.floating], kpts: Keypoints
    ) -> RefinedBoxes:
        """Refine fused stage-one boxes float[R, 7] (scores float[R]) with the keypoints of all
        contributing CAVs, everything in one frame; then BEV NMS (nms_iou). Boxes without a
        keypoint in their grid keep their stage-one box and score."""
        cfg = self.config
        b = np.asarray(boxes, np.float64).reshape(-1, 7)
        s1 = np.asarray(scores, np.float64).reshape(-1)
        if len(s1) != len(b):
            raise ValueError(f"RoiHead.refine: {len(b)} boxes but {len(s1)} scores")
        if kpts.channels != cfg.keypoint_channels:
            raise ValueError(
                f"RoiHead.refine: keypoints have {kpts.channels} features, the head expects "
                f"{cfg.keypoint_channels} (keypoints from another model?)"
            )
        if len(b) == 0:
            return RefinedBoxes(b, s1, np.zeros(0, np.bool_))
        was_training = self.training
        self.eval()
        try:
            dev = next(self.parameters()).device
            rois = torch.from_numpy(b).to(dev, torch.float32)
            out = self(
                rois,
                torch.zeros(len(b), dtype=torch.int64, device=dev),
                torch.from_numpy(kpts.xyz).to(dev),
                torch.from_numpy(kpts.features).to(dev),
                torch.zeros(len(kpts), dtype=torch.int64, device=dev),
            )
            new = decode_residuals(out.reg.double(), rois.double()).cpu().numpy()
            iou = out.iou.double().clamp(0.0, 1.0).cpu().numpy()
            has = out.num_keypoints.cpu().numpy() > 0
        finally:
            self.train(was_training)
        ok = has & np.isfinite(new).all(1) & (new[:, 3:6] > 0).all(1)
        refined_boxes = np.where(ok[:, None], new, b)
        if cfg.score == "iou":
            s2 = iou
        elif cfg.score == "product":
            s2 = np.sqrt(s1 * iou)
        else:
            s2 = s1
        sc = np.where(ok, s2, s1)
        keep = nms_bev(refined_boxes, sc, cfg.nms_iou)
        return RefinedBoxes(refined_boxes[keep], sc[keep], ok[keep])
