"""GevBEV detection stage one on P4: cls / IoU / reg / dir heads, losses, decoding, late fusion."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray
from torch import Tensor, nn

from gevbev_core.boxes.ops import boxes_iou_bev, decode_boxes, encode_boxes, nms_bev
from gevbev_core.data.types import Boxes3D
from gevbev_core.errors import ConfigError
from gevbev_core.model.heads.anchors import LABEL_POS, assign_anchors, make_anchors
from gevbev_core.model.sparse.compress import Sparse2D
from gevbev_core.model.sparse.conv import SubMConv2d
from gevbev_core.model.sparse.unet import ConvBnAct

__all__ = [
    "DetHeadConfig",
    "DetOutput",
    "DetTargets",
    "DetectionHead",
    "Detections",
    "FusedDetections",
    "late_fusion",
]

F64 = NDArray[np.float64]
Fl = NDArray[np.floating]
Counts = NDArray[np.integer[Any]]
_REG, _DIR = 6, 4  # H_reg: loc 3 + dim 3; H_dir: cos/sin differences to a and to a + pi


def _require(cond: bool, message: str) -> None:
    if not cond:
        raise ConfigError(message)


@dataclass(frozen=True, kw_only=True)
class DetHeadConfig:
    """Configuration of detection stage one; defaults = OPV2V (paper Implementation Details).

    - in_channels: width of P4 (64); channels / num_convs: width and number of the 3x3
      submanifold 2D convs (BN + LeakyReLU) on P4 before the heads; hidden: width of the
      Linear-BN-ReLU-Linear of each head (the reference's 32).
    - anchor_size: (l, w, h) m; OPV2V (4.41, 1.98, 1.64), V2V4Real (3.90, 1.60, 1.56).
    - anchor_z: box-centre height in OUR sensor frame (m). The reference's "z = 1.6 m" is not a
      height in this frame: here the LiDAR sits ~1.9 m above the ground (OPV2V lidar_pose z,
      synth LIDAR_HEIGHT), so the ground is at z ~ -1.9 and a 1.64 m tall car has its centre at
      ~ -1.9 + 0.82 = -1.1 m. Assignment uses BEV IoU only, so z only offsets the dz target.
    - anchor_yaws_deg: one anchor per yaw at every active P4 cell (0 and 90 deg).
    - pos_iou / neg_iou: BEV IoU above which an anchor is positive / below which negative.
    - best_anchor_min_iou: each used GT box's best anchor is positive when its IoU is at least
      this (None: off, as the GevBEV reference); see anchors.assign_anchors.
    - num_negatives: negatives sampled per sample (512).
    - min_gt_points: GT boxes with fewer points inside are not trained on (4: "<= 3 dropped").
    - smooth_l1_beta: transition of the smooth-L1 losses (1/9, SECOND / CIA-SSD's sigma 3).
    - w_cls, w_iou, w_reg, w_dir: loss weights.
    - cls_prior: initial foreground probability of the cls bias (keeps early BCE small).
    - score_threshold: kept detections have sigmoid(cls) > this (0.5). The GevBEV reference
      thresholds the classification probability and ranks by the rectified score; thresholding
      the rectified score at 0.5 would need a predicted IoU > 0.84 with exponent 4.
      threshold_rectified=True thresholds the rectified score instead.
    - iou_exponent: rectified score = sigmoid(cls) * clamp(iou, 0, 1) ** iou_exponent (4).
    - nms_iou: BEV IoU above which NMS drops the lower-scored box (0.15, OpenCOOD's BEV
      default; the GevBEV reference uses 0.01, i.e. any overlap, as cars never overlap in BEV).
    - pre_nms_max: at most this many candidates (highest rectified score) enter NMS per sample.
    - size_range: decoded boxes with any of l, w, h outside (min, max) m are dropped before NMS
      (degenerate regressions; the reference uses (1, 10), ours admits 12 m buses).
    """

    in_channels: int = 64
    channels: int = 64
    num_convs: int = 2
    hidden: int = 32
    anchor_size: tuple[float, float, float] = (4.41, 1.98, 1.64)
    anchor_z: float = -1.1
    anchor_yaws_deg: tuple[float, ...] = (0.0, 90.0)
    pos_iou: float = 0.4
    neg_iou: float = 0.2
    best_anchor_min_iou: float | None = 0.1
    num_negatives: int = 512
    min_gt_points: int = 4
    smooth_l1_beta: float = 1.0 / 9.0
    w_cls: float = 1.0
    w_iou: float = 1.0
    w_reg: float = 1.0
    w_dir: float = 1.0
    cls_prior: float = 0.01
    score_threshold: float = 0.5
    threshold_rectified: bool = False
    iou_exponent: float = 4.0
    nms_iou: float = 0.15
    pre_nms_max: int = 1000
    size_range: tuple[float, float] = (0.5, 20.0)
    leaky_slope: float = 0.01
    bn_momentum: float = 0.1

    def __post_init__(self) -> None:
        for name in ("in_channels", "channels", "hidden", "num_negatives", "pre_nms_max"):
            value = getattr(self, name)
            _require(
                isinstance(value, int) and value > 0,
                f"DetHeadConfig.{name} must be a positive int, got {value!r}",
            )
        _require(
            isinstance(self.num_convs, int) and self.num_convs >= 0,
            f"DetHeadConfig.num_convs must be an int >= 0, got {self.num_convs!r}",
        )
        _require(
            len(self.anchor_size) == 3 and all(s > 0 for s in self.anchor_size),
            f"DetHeadConfig.anchor_size must be 3 positive sizes (l, w, h) m, "
            f"got {self.anchor_size!r}",
        )
        _require(math.isfinite(self.anchor_z), "DetHeadConfig.anchor_z must be finite")
        _require(len(self.anchor_yaws_deg) >= 1, "DetHeadConfig.anchor_yaws_deg needs >= 1 yaw")
        _require(
            0.0 <= self.neg_iou <= self.pos_iou < 1.0,
            f"DetHeadConfig needs 0 <= neg_iou <= pos_iou < 1, got {self.neg_iou}, {self.pos_iou}",
        )
        _require(
            self.best_anchor_min_iou is None or 0.0 < self.best_anchor_min_iou <= 1.0,
            f"DetHeadConfig.best_anchor_min_iou must be None or in (0, 1], "
            f"got {self.best_anchor_min_iou}",
        )
        _require(self.min_gt_points >= 0, "DetHeadConfig.min_gt_points must be >= 0")
        _require(self.smooth_l1_beta > 0, "DetHeadConfig.smooth_l1_beta must be > 0")
        for name in ("w_cls", "w_iou", "w_reg", "w_dir"):
            _require(getattr(self, name) >= 0, f"DetHeadConfig.{name} must be >= 0")
        _require(0.0 < self.cls_prior < 1.0, "DetHeadConfig.cls_prior must be in (0, 1)")
        _require(
            0.0 <= self.score_threshold < 1.0, "DetHeadConfig.score_threshold must be in [0, 1)"
        )
        _require(self.iou_exponent >= 0, "DetHeadConfig.iou_exponent must be >= 0")
        _require(0.0 <= self.nms_iou <= 1.0, "DetHeadConfig.nms_iou must be in [0, 1]")
        lo, hi = self.size_range
        _require(0 <= lo < hi, f"DetHeadConfig.size_range must be (min, max), got {lo, hi}")

    @property
    def num_anchors(self) -> int:
        """Anchors per active cell."""
        return len(self.anchor_yaws_deg)

    @property
    def anchor_yaws(self) -> tuple[float, ...]:
        """Anchor yaws in rad."""
        return tuple(math.radians(y) for y in self.anchor_yaws_deg)

    @staticmethod
    def opv2v() -> DetHeadConfig:
        return DetHeadConfig()

    @staticmethod
    def v2v4real() -> DetHeadConfig:
        """V2V4Real anchors; anchor_z keeps the OPV2V mounting height: set it from the data."""
        return DetHeadConfig(anchor_size=(3.90, 1.60, 1.56), anchor_z=-1.9 + 0.78)

    @staticmethod
    def from_dict(data: Mapping[str, Any], *, source: str = "<dict>") -> DetHeadConfig:
        """Build from a mapping (e.g. parsed YAML); lists become tuples; unknown keys raise."""
        known = {f.name for f in dataclasses.fields(DetHeadConfig)}
        unknown = sorted(set(data) - known)
        _require(
            not unknown, f"{source}: unknown detection head keys {unknown}; known: {sorted(known)}"
        )
        kwargs: dict[str, Any] = {
            k: tuple(v) if isinstance(v, list) else v for k, v in data.items()
        }
        try:
            return DetHeadConfig(**kwargs)
        except TypeError as exc:
            raise ConfigError(f"{source}: bad detection head configuration: {exc}") from exc


@dataclass(frozen=True, eq=False)
class DetOutput:
    """Per-anchor predictions at the M active P4 cells, A anchors per cell.

    cells: the input Sparse2D (rows sorted by (b, y, x)); batch: int64[M] sample of each row;
    anchors: float32[M, A, 7]; cls: float[M, A] logits; iou: float[M, A] predicted IoU
    (unbounded regression); reg: float[M, A, 6] H_reg deltas; dir: float[M, A, 4] H_dir deltas
    (encode_boxes layout: deltas = [reg, dir]).
    """

    cells: Sparse2D
    batch: Tensor
    anchors: Tensor
    cls: Tensor
    iou: Tensor
    reg: Tensor
    dir: Tensor

    @property
    def batch_size(self) -> int:
        return self.cells.batch_size

    @property
    def deltas(self) -> Tensor:
        """Float[M, A, 10] box deltas in encode_boxes layout."""
        return torch.cat([self.reg, self.dir], dim=-1)

    def sample_rows(self, b: int) -> slice:
        """Rows of sample b (rows are sorted by batch index)."""
        lo, hi = torch.searchsorted(self.batch, torch.tensor([b, b + 1], device=self.batch.device))
        return slice(int(lo), int(hi))


@dataclass(frozen=True, eq=False)
class DetTargets:
    """Training targets of a DetOutput: labels int64[M, A] (1 / 0 / -1 = pos / neg / ignored);
    gt_boxes float32[M, A, 7] matched GT box (zeros unless positive); deltas float32[M, A, 10]
    encode_boxes(gt, anchor) (zeros unless positive).
    """

    labels: Tensor
    gt_boxes: Tensor
    deltas: Tensor


@dataclass(frozen=True, eq=False)
class Detections:
    """Stage-one boxes of one sample, sensor frame: boxes float64[K, 7], scores float64[K]
    (rectified, highest first), cls_scores float64[K] sigmoid(cls), ious float64[K] predicted
    IoU clamped to [0, 1]."""

    boxes: F64
    scores: F64
    cls_scores: F64
    ious: F64

    def __len__(self) -> int:
        return int(self.boxes.shape[0])


@dataclass(frozen=True, eq=False)
class FusedDetections:
    """Late-fused boxes in the ego frame: boxes float64[K, 7], scores float64[K] (highest
    first), source int64[K] index of the CAV whose box survived."""

    boxes: F64
    scores: F64
    source: NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.boxes.shape[0])


def _mlp(cin: int, hidden: int, cout: int, momentum: float) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(cin, hidden, bias=False),
        nn.BatchNorm1d(hidden, momentum=momentum),
        nn.ReLU(inplace=True),
        nn.Linear(hidden, cout),
    )


class DetectionHead(nn.Module):
    """Stage one of the GevBEV detection head (CIA-SSD style) on the P4 BEV map.

    forward(p4: Sparse2D) -> DetOutput: submanifold 3x3 convs keep the active cells, so anchors
    sit only at observed cells (paper: "two reference anchors at each observation point").
    loss(out, gt_boxes, gt_num_points) -> (total, {"cls", "iou", "reg", "dir"}).
    decode(out) -> list[Detections], one per sample, after score threshold and rotated NMS.
    CPU or CUDA (assignment, IoU targets and NMS run in numpy on the CPU). Zero active cells
    give empty outputs; BatchNorm needs at least 2 cells in a training batch.
    """

    def __init__(self, config: DetHeadConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config if config is not None else DetHeadConfig()
        convs: list[nn.Module] = []
        cin = cfg.in_channels
        for _ in range(cfg.num_convs):
            conv = SubMConv2d(cin, cfg.channels, 3, indice_key="det_subm3")
            convs.append(
                ConvBnAct(conv, cfg.channels, slope=cfg.leaky_slope, momentum=cfg.bn_momentum)
            )
            cin = cfg.channels
        self.convs = nn.Sequential(*convs)
        a, mom = cfg.num_anchors, cfg.bn_momentum
        self.cls_head = _mlp(cin, cfg.hidden, a, mom)
        self.iou_head = _mlp(cin, cfg.hidden, a, mom)
        self.reg_head = _mlp(cin, cfg.hidden, a * _REG, mom)
        self.dir_head = _mlp(cin, cfg.hidden, a * _DIR, mom)
        self.reset_head_parameters()

    def reset_head_parameters(self) -> None:
        """cls bias at the logit of cls_prior; zero box deltas, so initial boxes = anchors."""
        last_cls = self.cls_head[-1]
        assert isinstance(last_cls, nn.Linear)
        nn.init.constant_(
            last_cls.bias, -math.log((1 - self.config.cls_prior) / self.config.cls_prior)
        )
        for head in (self.reg_head, self.dir_head):
            last = head[-1]
            assert isinstance(last, nn.Linear)
            nn.init.normal_(last.weight, std=1e-3)
            nn.init.zeros_(last.bias)

    def anchors(self, p4: Sparse2D) -> Tensor:
        """Float32[M, A, 7] anchors at the active cells of p4."""
        cfg = self.config
        return make_anchors(p4.cell_centers(), cfg.anchor_size, cfg.anchor_z, cfg.anchor_yaws)

    def forward(self, p4: Sparse2D) -> DetOutput:
        cfg = self.config
        if p4.features.shape[1] != cfg.in_channels:
            raise ValueError(
                f"DetectionHead expects {cfg.in_channels} P4 channels, got {p4.features.shape[1]}"
            )
        m, a = p4.num_cells, cfg.num_anchors
        anchors = self.anchors(p4)
        batch = p4.coords[:, 0].to(torch.int64)
        if m == 0:
            # Keep the outputs in the autograd graph (of the input and of this head) so that a
            # loss over an empty batch can still run backward.
            last = self.cls_head[-1]
            assert isinstance(last, nn.Linear)
            zero = p4.features.sum() * 0.0 + last.bias.sum() * 0.0
            return DetOutput(
                p4,
                batch,
                anchors,
                p4.features.new_zeros((0, a)) + zero,
                p4.features.new_zeros((0, a)) + zero,
                p4.features.new_zeros((0, a, _REG)) + zero,
                p4.features.new_zeros((0, a, _DIR)) + zero,
            )
        x = self.convs(p4.tensor).features
        return DetOutput(
            p4,
            batch,
            anchors,
            self.cls_head(x),
            self.iou_head(x),
            self.reg_head(x).view(m, a, _REG),
            self.dir_head(x).view(m, a, _DIR),
        )

    # ------------------------------------------------------------------------------ training

    def _used_gt(self, boxes: F64, num_points: Counts | None, b: int) -> NDArray[np.bool_]:
        if num_points is None:
            return np.ones(len(boxes), bool)
        npts = np.asarray(num_points).reshape(-1)
        if npts.shape != (len(boxes),):
            raise ValueError(
                f"gt_num_points[{b}] has {npts.shape[0]} entries for {len(boxes)} GT boxes"
            )
        return np.asarray(npts >= self.config.min_gt_points, np.bool_)

    @torch.no_grad()
    def targets(
        self,
        out: DetOutput,
        gt_boxes: Sequence[Fl],
        gt_num_points: Sequence[Counts] | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> DetTargets:
        """Assign the anchors of every sample (see anchors.assign_anchors).

        gt_boxes[b]: float[G_b, 7] GT boxes of sample b in its sensor frame; gt_num_points[b]:
        int[G_b] LiDAR points inside each (count_points_in_boxes): boxes with fewer than
        min_gt_points are not trained on; None: all boxes are used.
        """
        cfg = self.config
        if len(gt_boxes) != out.batch_size:
            raise ValueError(f"{len(gt_boxes)} GT box arrays for a batch of {out.batch_size}")
        if gt_num_points is not None and len(gt_num_points) != out.batch_size:
            raise ValueError(f"{len(gt_num_points)} gt_num_points for a batch of {out.batch_size}")
        m, a = out.anchors.shape[:2]
        labels = np.full((m * a,), -1, np.int64)
        matched = np.zeros((m * a, 7), np.float64)
        anchors = out.anchors.detach().cpu().to(torch.float64).numpy().reshape(-1, 7)
        for b in range(out.batch_size):
            rows = out.sample_rows(b)
            lo, hi = rows.start * a, rows.stop * a
            boxes = np.asarray(gt_boxes[b], np.float64).reshape(-1, 7)
            npts = None if gt_num_points is None else gt_num_points[b]
            asg = assign_anchors(
                anchors[lo:hi],
                boxes,
                self._used_gt(boxes, npts, b),
                pos_iou=cfg.pos_iou,
                neg_iou=cfg.neg_iou,
                num_negatives=cfg.num_negatives,
                best_anchor_min_iou=cfg.best_anchor_min_iou,
                generator=generator,
            )
            labels[lo:hi] = asg.labels
            pos = asg.positives
            matched[lo + pos] = boxes[asg.gt_index[pos]]
        is_pos = labels == LABEL_POS
        deltas = np.zeros((m * a, 10))
        if is_pos.any():
            deltas[is_pos] = encode_boxes(matched[is_pos], anchors[is_pos])
        dev = out.anchors.device
        return DetTargets(
            torch.from_numpy(labels).view(m, a).to(dev),
            torch.from_numpy(matched).to(torch.float32).view(m, a, 7).to(dev),
            torch.from_numpy(deltas).to(torch.float32).view(m, a, 10).to(dev),
        )

    def loss(
        self,
        out: DetOutput,
        gt_boxes: Sequence[Fl],
        gt_num_points: Sequence[Counts] | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Total stage-one loss and its terms {"cls", "iou", "reg", "dir"} (unweighted).

        cls: BCE with logits, mean over positives and sampled negatives. iou: smooth-L1 between
        the predicted IoU and the BEV IoU of the (detached) decoded box with its matched GT,
        mean over positives. reg / dir: smooth-L1 of the 6 H_reg / 4 H_dir deltas, mean over
        the positives' elements. Without positives the last three are 0 (still in the graph).
        """
        cfg = self.config
        tgt = self.targets(out, gt_boxes, gt_num_points, generator=generator)
        zero = (out.cls.sum() + out.iou.sum() + out.reg.sum() + out.dir.sum()) * 0.0
        cared = tgt.labels >= 0
        pos = tgt.labels == LABEL_POS
        if bool(cared.any()):
            loss_cls = F.binary_cross_entropy_with_logits(
                out.cls[cared], (tgt.labels[cared] == LABEL_POS).to(out.cls.dtype)
            )
        else:
            loss_cls = zero
        beta = cfg.smooth_l1_beta
        if bool(pos.any()):
            reg_t, dir_t = tgt.deltas[pos][:, :_REG], tgt.deltas[pos][:, _REG:]
            loss_reg = F.smooth_l1_loss(out.reg[pos], reg_t, beta=beta)
            loss_dir = F.smooth_l1_loss(out.dir[pos], dir_t, beta=beta)
            iou_t = self._decoded_iou(out, pos, tgt.gt_boxes[pos])
            loss_iou = F.smooth_l1_loss(out.iou[pos], iou_t, beta=beta)
        else:
            loss_reg = loss_dir = loss_iou = zero
        terms = {"cls": loss_cls, "iou": loss_iou, "reg": loss_reg, "dir": loss_dir}
        total = (
            cfg.w_cls * loss_cls
            + cfg.w_iou * loss_iou
            + cfg.w_reg * loss_reg
            + cfg.w_dir * loss_dir
            + zero
        )
        return total, terms

    @staticmethod
    def _decoded_iou(out: DetOutput, pos: Tensor, gt: Tensor) -> Tensor:
        """Float[P] BEV IoU of the decoded positive boxes (no gradient) with their GT boxes."""
        with torch.no_grad():
            pred = decode_boxes(out.deltas[pos].to(torch.float64), out.anchors[pos].double())
            pred_np = pred.cpu().numpy()
            gt_np = gt.cpu().to(torch.float64).numpy()
            # Against the distinct matched GT boxes only: the matrix is [P, G_used], not [P, P].
            uniq, inv = np.unique(gt_np, axis=0, return_inverse=True)
            inv = inv.reshape(-1)
            iou = boxes_iou_bev(pred_np, uniq)[np.arange(len(pred_np)), inv]
        return torch.from_numpy(iou).to(device=out.iou.device, dtype=out.iou.dtype)

    # ------------------------------------------------------------------------------ inference

    @torch.no_grad()
    def decode(self, out: DetOutput) -> list[Detections]:
        """Per sample: decoded boxes with sigmoid(cls) > score_threshold (see DetHeadConfig),
        plausible sizes, the pre_nms_max best by rectified score, then rotated BEV NMS."""
        cfg = self.config
        a = out.cls.shape[1]
        prob = torch.sigmoid(out.cls.detach()).to(torch.float64).reshape(-1)
        iou = out.iou.detach().to(torch.float64).clamp(0.0, 1.0).reshape(-1)
        rect = prob * iou**cfg.iou_exponent
        # Only the candidates above the threshold are decoded: usually a few hundred of ~16k.
        cand = torch.nonzero((rect if cfg.threshold_rectified else prob) > cfg.score_threshold)
        cand = cand.reshape(-1)
        deltas = out.deltas.detach().reshape(-1, 10)[cand].to(torch.float64)
        boxes = decode_boxes(deltas, out.anchors.reshape(-1, 7)[cand].to(torch.float64))
        lo, hi = cfg.size_range
        ok = ((boxes[:, 3:6] > lo) & (boxes[:, 3:6] < hi)).all(dim=1)
        cand, boxes = cand[ok], boxes[ok]
        boxes_np = boxes.cpu().numpy()
        prob_np, iou_np, rect_np = (t[cand].cpu().numpy() for t in (prob, iou, rect))
        sample = torch.div(cand, a, rounding_mode="floor")
        sample_np = out.batch.index_select(0, sample).cpu().numpy()
        result = []
        for b in range(out.batch_size):
            k = np.flatnonzero(sample_np == b)
            top = k[np.argsort(-rect_np[k], kind="stable")[: cfg.pre_nms_max]]
            sel = top[nms_bev(boxes_np[top], rect_np[top], cfg.nms_iou)]
            result.append(Detections(boxes_np[sel], rect_np[sel], prob_np[sel], iou_np[sel]))
        return result


def late_fusion(
    boxes_list: Sequence[Fl],
    scores_list: Sequence[Fl],
    transforms_to_ego: Sequence[Fl],
    *,
    iou_threshold: float = 0.15,
) -> FusedDetections:
    """Fuse per-CAV boxes in the ego frame by rotated BEV NMS across CAVs (pure numpy).

    boxes_list[i]: float[K_i, 7] boxes of CAV i in its sensor frame; scores_list[i]: float[K_i]
    (the rectified stage-one scores); transforms_to_ego[i]: float64[4, 4] T_ego_from_cav_i
    (identity for the ego itself). Only the rotation about z enters the yaw (boxes stay
    upright). Overlapping boxes (IoU > iou_threshold) from any CAVs keep the highest score.
    """
    n = len(boxes_list)
    if len(scores_list) != n or len(transforms_to_ego) != n:
        raise ValueError(
            f"late_fusion: {n} box arrays, {len(scores_list)} score arrays and "
            f"{len(transforms_to_ego)} transforms: give one of each per CAV"
        )
    boxes: list[F64] = [np.zeros((0, 7))]
    scores: list[F64] = [np.zeros(0)]
    source: list[NDArray[np.int64]] = [np.zeros(0, np.int64)]
    for i, (bx, sc, tf) in enumerate(zip(boxes_list, scores_list, transforms_to_ego, strict=True)):
        b = np.asarray(bx, np.float64).reshape(-1, 7)
        s = np.asarray(sc, np.float64).reshape(-1)
        t = np.asarray(tf, np.float64)
        if len(s) != len(b) or t.shape != (4, 4):
            raise ValueError(
                f"late_fusion: CAV {i} has {len(b)} boxes, {len(s)} scores and a transform of "
                f"shape {t.shape} (needs equal counts and 4x4)"
            )
        boxes.append(Boxes3D(b, "cav").transformed(t, "ego").data)
        scores.append(s)
        source.append(np.full(len(b), i, np.int64))
    all_b, all_s, all_src = np.concatenate(boxes), np.concatenate(scores), np.concatenate(source)
    keep = nms_bev(all_b, all_s, iou_threshold)
    return FusedDetections(all_b[keep], all_s[keep], all_src[keep])
