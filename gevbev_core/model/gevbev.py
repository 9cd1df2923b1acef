"""The GevBEV model: backbone, road and object distribution heads, stage-one detection head."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn

from gevbev_core.data.augment import FreeSpaceConfig
from gevbev_core.errors import ConfigError
from gevbev_core.evidential.field import EvidenceField
from gevbev_core.model.config import BackboneConfig
from gevbev_core.model.heads.det import DetectionHead, Detections, DetHeadConfig, DetOutput
from gevbev_core.model.heads.dist import DistHeadConfig, DistOutput, DistributionHead
from gevbev_core.model.heads.dist_fields import SoftmaxField
from gevbev_core.model.heads.keypoints import Keypoints, keypoint_rows
from gevbev_core.model.heads.roi import RoiHead, RoiHeadConfig
from gevbev_core.model.sparse.backbone import Backbone, BackboneOutput
from gevbev_core.model.sparse.compress import Sparse2D
from gevbev_core.model.sparse.voxelize import PointBatch

__all__ = ["VARIANTS", "GevBEV", "ModelConfig", "ModelOutput", "Prediction", "TargetBatch"]

Variant = Literal["gevbev", "evibev", "bev", "gevbev-nofs"]
VARIANTS: tuple[Variant, ...] = ("gevbev", "evibev", "bev", "gevbev-nofs")
LAYERS = ("road", "object")


@dataclass(frozen=True, kw_only=True)
class ModelConfig:
    """The whole model. variant picks the heads' variant and free space (paper ablations):
    gevbev (full), evibev (no Gaussian spread), bev (softmax + cross-entropy), gevbev-nofs
    (gevbev without free-space augmentation). Head configs' `variant` is set from it.
    roi_head: stage two (keypoints + RoI refinement), None for a stage-one-only model.
    shared_expansion: the road and object heads share one coordinate expansion, computed once
    (their expansion settings must agree); each keeps its own MLP."""

    variant: Variant = "gevbev"
    backbone: BackboneConfig = field(default_factory=BackboneConfig.fast)
    road_head: DistHeadConfig = field(default_factory=DistHeadConfig)
    object_head: DistHeadConfig = field(default_factory=DistHeadConfig)
    det_head: DetHeadConfig = field(default_factory=DetHeadConfig)
    free_space: FreeSpaceConfig | None = field(default_factory=FreeSpaceConfig)
    weights: tuple[float, float, float] = (1.0, 1.0, 1.0)  # road, object, detection
    roi_head: RoiHeadConfig | None = None
    shared_expansion: bool = False

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ConfigError(f"unknown variant {self.variant!r}: use one of {VARIANTS}")
        head_variant = "gevbev" if self.variant == "gevbev-nofs" else self.variant
        for name in ("road_head", "object_head"):
            cfg = getattr(self, name)
            if cfg.variant != head_variant:
                object.__setattr__(self, name, dataclasses.replace(cfg, variant=head_variant))
        if self.variant == "gevbev-nofs" and self.free_space is not None:
            object.__setattr__(self, "free_space", None)
        expansion = ("in_channels", "channels", "expansion_kernels", "leaky_slope", "executor")
        if self.shared_expansion and any(
            getattr(self.road_head, k) != getattr(self.object_head, k) for k in expansion
        ):
            raise ConfigError(f"shared_expansion: the heads' {expansion} must agree")

    @staticmethod
    def for_variant(variant: str, *, paper_backbone: bool = False) -> ModelConfig:
        backbone = BackboneConfig.paper() if paper_backbone else BackboneConfig.fast()
        return ModelConfig(variant=variant, backbone=backbone)  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(data: Mapping[str, Any], *, source: str = "<dict>") -> ModelConfig:
        def tuples(d: Mapping[str, Any]) -> dict[str, Any]:
            return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}

        try:
            fs = data.get("free_space")
            roi = data.get("roi_head")
            return ModelConfig(
                variant=data["variant"],
                backbone=BackboneConfig.from_dict(data["backbone"], source=source),
                road_head=DistHeadConfig(**tuples(data["road_head"])),
                object_head=DistHeadConfig(**tuples(data["object_head"])),
                det_head=DetHeadConfig.from_dict(data["det_head"], source=source),
                free_space=FreeSpaceConfig(**tuples(fs)) if fs is not None else None,
                weights=tuple(data.get("weights", (1.0, 1.0, 1.0))),
                roi_head=RoiHeadConfig.from_dict(roi, source=source) if roi else None,
                shared_expansion=bool(data.get("shared_expansion", False)),
            )
        except (KeyError, TypeError) as exc:
            raise ConfigError(f"{source}: bad model configuration ({exc})") from exc


@dataclass(frozen=True, eq=False)
class ModelOutput:
    backbone: BackboneOutput
    road: DistOutput
    object: DistOutput
    det: DetOutput


@dataclass(frozen=True, eq=False)
class TargetBatch:
    """Training targets of a batch of B samples (sensor / ego frame of each sample).

    road_xy / object_xy: float32[M, 2]; *_labels: int64[M] (1 fg, 0 bg, -1 ignored);
    *_batch: int64[M] sample index; gt_boxes[b]: float[K_b, 7]; gt_num_points[b]: int[K_b].
    """

    road_xy: Tensor
    road_labels: Tensor
    road_batch: Tensor
    object_xy: Tensor
    object_labels: Tensor
    object_batch: Tensor
    gt_boxes: Sequence[NDArray[np.floating]]
    gt_num_points: Sequence[NDArray[np.floating] | NDArray[np.integer]]


@dataclass(frozen=True)
class Prediction:
    """What one CAV's model gives for one frame, in its sensor frame `frame_id`; keypoints:
    what it shares for stage two (None when the model has no RoI head)."""

    frame_id: str
    road: EvidenceField | SoftmaxField
    object: EvidenceField | SoftmaxField
    detections: Detections
    keypoints: Keypoints | None = None


def bf16_native() -> bool:
    """Whether this CPU has bfloat16 instructions (avx512_bf16 or AMX); oneDNN's own check
    only asks for AVX-512 and accepts CPUs that emulate bf16, slower than float32."""
    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except (AttributeError, RuntimeError):
        return False


class GevBEV(nn.Module):
    """forward(points) -> ModelOutput; loss(out, targets, epoch); predict(points, frame_ids)."""

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        self.config = config = config if config is not None else ModelConfig()
        self.backbone = Backbone(config.backbone)
        self.road_head = DistributionHead(config.road_head)
        self.object_head = DistributionHead(config.object_head)
        self.det_head = DetectionHead(config.det_head)
        self.roi_head = RoiHead(config.roi_head) if config.roi_head is not None else None
        if config.shared_expansion:
            self.object_head.expansion = self.road_head.expansion

    def set_head_precision(self, precision: str) -> None:
        """Precision of the distribution heads' dense expansion convs at inference: "fp32"
        (default) or "bf16" (about 2x faster convs on CPUs with native bfloat16, evidence
        within ~0.2 %; accuracy cost in docs/RESULTS.md). Raises ConfigError for "bf16" where
        the CPU would emulate it (much slower) or for an unknown name."""
        if precision not in ("fp32", "bf16"):
            raise ConfigError(f"head precision must be fp32 or bf16, got {precision!r}")
        dtype = torch.bfloat16 if precision == "bf16" else None
        on_cpu = next(self.parameters()).device.type == "cpu"
        if dtype is not None and on_cpu and not bf16_native():
            raise ConfigError(
                "head precision bf16: this CPU has no native bfloat16 (avx512_bf16 / AMX); "
                "use fp32"
            )
        for head in (self.road_head, self.object_head):
            head.expansion.dense_dtype = dtype

    def map_heads(self, p2: Sparse2D) -> tuple[DistOutput, DistOutput]:
        """The road and object heads' outputs on P2 (a shared expansion computed once)."""
        if not self.config.shared_expansion:
            return self.road_head(p2), self.object_head(p2)
        expanded = self.road_head.expand(p2)
        return self.road_head.predict(expanded), self.object_head.predict(expanded)

    def forward(self, points: PointBatch) -> ModelOutput:
        feats = self.backbone(points)
        road, obj = self.map_heads(feats.p2)
        return ModelOutput(backbone=feats, road=road, object=obj, det=self.det_head(feats.p4))

    def loss(
        self,
        out: ModelOutput,
        targets: TargetBatch,
        *,
        epoch: float,
        annealing_epochs: float,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, dict[str, float]]:
        """Weighted sum of the road, object and detection losses; terms for logging."""
        w_road, w_obj, w_det = self.config.weights
        road, road_terms = self.road_head.loss(
            out.road,
            targets.road_xy,
            targets.road_labels,
            targets.road_batch,
            epoch=epoch,
            annealing_epochs=annealing_epochs,
        )
        obj, obj_terms = self.object_head.loss(
            out.object,
            targets.object_xy,
            targets.object_labels,
            targets.object_batch,
            epoch=epoch,
            annealing_epochs=annealing_epochs,
        )
        det, det_terms = self.det_head.loss(
            out.det,
            targets.gt_boxes,
            [np.asarray(n, np.float64) for n in targets.gt_num_points],
            generator=generator,
        )
        total = w_road * road + w_obj * obj + w_det * det
        terms = {
            "loss": float(total.detach()),
            "road": road_terms["loss"],
            "road_acc": road_terms["accuracy"],
            "object": obj_terms["loss"],
            "object_acc": obj_terms["accuracy"],
            "det": float(det.detach()),
            **{f"det_{k}": float(v.detach()) for k, v in det_terms.items()},
        }
        return total, terms

    @torch.no_grad()
    def predict(self, points: PointBatch, frame_ids: Sequence[str]) -> list[Prediction]:
        """Eval-mode inference: per sample the two fields and the stage-one detections."""
        was_training = self.training
        self.eval()
        try:
            out = self(points)
            road: Sequence[EvidenceField | SoftmaxField] = self.road_head.to_fields(
                out.road, frame_ids
            )
            obj: Sequence[EvidenceField | SoftmaxField] = self.object_head.to_fields(
                out.object, frame_ids
            )
            dets = self.det_head.decode(out.det)
            kpts: list[Keypoints | None] = [None] * len(dets)
            if self.roi_head is not None:
                kpts = list(self.keypoints(out.backbone, points, dets, frame_ids))
        finally:
            self.train(was_training)
        return [
            Prediction(fid, r, o, d, k)
            for fid, r, o, d, k in zip(frame_ids, road, obj, dets, kpts, strict=True)
        ]

    def keypoint_candidates(
        self, feats: BackboneOutput, points: PointBatch, b: int
    ) -> tuple[Tensor, NDArray[np.bool_], Tensor]:
        """Sample b's points inside the grid: xyz float[M_b, 3], real bool[M_b] (LiDAR
        returns, not free-space points) and their rows int64[M_b] in feats, for
        self.backbone.p0(feats, rows[...]) of the ones chosen."""
        rows = torch.nonzero(feats.point_batch == b).reshape(-1)
        real = points.intensity.index_select(0, feats.point_index.index_select(0, rows)) >= 0
        return feats.point_xyz.index_select(0, rows), real.cpu().numpy(), rows

    @torch.no_grad()
    def keypoints(
        self,
        feats: BackboneOutput,
        points: PointBatch,
        detections: Sequence[Detections],
        frame_ids: Sequence[str],
    ) -> list[Keypoints]:
        """Per sample: the keypoints it shares for stage two (keypoint_rows inside its own
        proposals) with their learned features."""
        if self.roi_head is None:
            raise ConfigError("GevBEV.keypoints: this model has no RoI head (stage two)")
        cfg = self.roi_head.config
        out = []
        for b, (det, fid) in enumerate(zip(detections, frame_ids, strict=True)):
            xyz, real, point_rows = self.keypoint_candidates(feats, points, b)
            rows = keypoint_rows(
                xyz.cpu().numpy(),
                real,
                det.boxes,
                margin=cfg.keypoint_margin,
                max_keypoints=cfg.max_keypoints,
            )
            idx = torch.from_numpy(rows).to(xyz.device)
            p0 = self.backbone.p0(feats, point_rows.index_select(0, idx))
            f = self.roi_head.keypoint_features(p0)
            out.append(
                Keypoints(xyz.index_select(0, idx).cpu().numpy(), f.float().cpu().numpy(), fid)
            )
        return out
