"""Stage-two training: the RoI head on a frozen, trained stage one (FPV-RCNN's two phases)."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn

from gevbev_core.data.opv2v import Opv2vScenario
from gevbev_core.data.sample import CropRange, build_sample
from gevbev_core.data.types import ScenarioFrame
from gevbev_core.errors import ConfigError
from gevbev_core.model.checkpoint import load_checkpoint
from gevbev_core.model.gevbev import GevBEV
from gevbev_core.model.heads.det import late_fusion
from gevbev_core.model.heads.keypoints import keypoint_rows
from gevbev_core.model.heads.roi import RoiHeadConfig
from gevbev_core.model.sparse.voxelize import PointBatch
from gevbev_core.train.data import as_ego, find_scenarios

__all__ = ["STAGE_TWO_DEFAULTS", "CavCache", "EgoSample", "StageTwo", "cache_frame"]

#: TrainConfig of `gevbev train --stage two` unless given.
STAGE_TWO_DEFAULTS: dict[str, Any] = {
    "steps": 2000,
    "batch_size": 4,
    "milestones": (0.6, 0.9),
    "log_every": 100,
}
#: Checkpoint entries that are weights or optimiser state, not the record of a run.
_WEIGHTS = ("model", "optimizer", "scheduler", "sources")

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class CavCache:
    """One CAV's frozen stage-one output for one frame, its sensor frame: proposals
    float64[P, 7] and scores float64[P]; keypoint xyz float32[Q, 3] and P0 features
    float16[Q, 64] (the learned keypoint projection is trained, so P0 is kept)."""

    proposals: F64
    scores: F64
    xyz: F32
    p0: NDArray[np.float16]


@dataclass(frozen=True)
class EgoSample:
    """One training sample: a frame seen from one ego; caches[i] and t_ego_from_cav[i]
    (float64[4, 4]) per CAV, gt float64[G, 7] in the ego frame."""

    caches: tuple[CavCache, ...]
    t_ego_from_cav: F64
    gt: F64


@torch.no_grad()
def cache_frame(model: GevBEV, frame: ScenarioFrame) -> list[EgoSample]:
    """Stage one on every CAV of the frame (each in its own frame), keypoints inside its
    proposals and its GT boxes (a training augmentation: at inference a CAV shares the ones
    inside its proposals only), and one EgoSample per CAV as the ego."""
    from gevbev_core.eval.run import cav_samples

    if model.roi_head is None:
        raise ConfigError("cache_frame: the model has no RoI head")
    cfg = model.roi_head.config
    samples = cav_samples(frame, model)
    points = PointBatch.from_clouds([(s.points, s.intensity) for s in samples])
    feats = model.backbone(points)
    dets = model.det_head.decode(model.det_head(feats.p4))
    caches = {}
    for b, (s, det) in enumerate(zip(samples, dets, strict=True)):
        xyz, real, point_rows = model.keypoint_candidates(feats, points, b)
        xyz_np = xyz.numpy()
        # Inside its proposals AND its GT boxes: more than it shares at inference (proposals
        # only), so that jittered GT RoIs see keypoints too. Measured against inference-exact
        # selection (docs/RESULTS.md, stage two): AP@0.7 24.9 vs 22.9 on 30 test frames.
        rows = keypoint_rows(
            xyz_np,
            real,
            np.concatenate([det.boxes, s.boxes.data]),
            margin=cfg.keypoint_margin,
            max_keypoints=cfg.max_keypoints,
        )
        idx = torch.from_numpy(rows).to(point_rows.device)
        p0 = model.backbone.p0(feats, point_rows.index_select(0, idx))
        caches[s.cav_ids[0]] = CavCache(
            det.boxes, det.scores, xyz_np[rows], p0.cpu().numpy().astype(np.float16)
        )
    out = []
    for cav in frame.cavs:
        truth = build_sample(as_ego(frame, cav.cav_id), crop=CropRange())
        out.append(
            EgoSample(
                tuple(caches[c] for c in truth.cav_ids),
                np.asarray(truth.t_ego_from_cav, np.float64),
                np.asarray(truth.boxes.data, np.float64),
            )
        )
    return out


def _jittered(gt: F64, cfg: RoiHeadConfig, rng: np.random.Generator) -> F64:
    """cfg.jitter_per_gt noisy copies of each GT box float64[G * n, 7]."""
    b = np.repeat(gt, cfg.jitter_per_gt, axis=0)
    if len(b) == 0:
        return b
    b[:, :2] += rng.normal(0.0, cfg.jitter_xy, (len(b), 2))
    b[:, 3:6] *= np.exp(rng.normal(0.0, cfg.jitter_size, (len(b), 3)))
    b[:, 6] += np.radians(rng.normal(0.0, cfg.jitter_yaw_deg, len(b)))
    return b


def _batch(
    samples: Sequence[EgoSample], cfg: RoiHeadConfig, rng: np.random.Generator
) -> tuple[list[F64], list[F64], list[F32], list[NDArray[np.float16]]]:
    """Per sample: its RoIs (fused proposals + jittered GT, at most max_rois), its GT, and all
    CAVs' keypoints in the ego frame."""
    rois, gts, xyzs, p0s = [], [], [], []
    for s in samples:
        fused = late_fusion(
            [c.proposals for c in s.caches], [c.scores for c in s.caches], list(s.t_ego_from_cav)
        )
        r = np.concatenate([fused.boxes, _jittered(s.gt, cfg, rng)])
        if len(r) > cfg.max_rois:
            r = r[rng.choice(len(r), cfg.max_rois, replace=False)]
        xyz = [
            (c.xyz.astype(np.float64) @ t[:3, :3].T + t[:3, 3]).astype(np.float32)
            for c, t in zip(s.caches, s.t_ego_from_cav, strict=True)
        ]
        rois.append(r)
        gts.append(s.gt)
        xyzs.append(np.concatenate(xyz))
        p0s.append(np.concatenate([c.p0 for c in s.caches]))
    return rois, gts, xyzs, p0s


def _stage_one_model(init: Path, roi: RoiHeadConfig) -> tuple[GevBEV, dict[str, Any]]:
    stage_one, state = load_checkpoint(init)
    config = dataclasses.replace(stage_one.config, roi_head=roi)
    model = GevBEV(config)
    missing, unexpected = model.load_state_dict(stage_one.state_dict(), strict=False)
    if unexpected or any(not k.startswith("roi_head.") for k in missing):
        raise ConfigError(f"{init}: does not match the stage-one model ({unexpected, missing})")
    return model, state


def _frames(data: Path, every: int) -> list[tuple[Opv2vScenario, int]]:
    frames = []
    for sdir in find_scenarios(data):
        sc = Opv2vScenario(sdir)
        frames += [(sc, fi) for fi in sc.frame_indices[::every]]
    return frames


class StageTwo:
    """The loop's Stage (loop.Stage) training the RoI head `roi` on the frozen stage one of
    checkpoint `init`. Building it is FPV-RCNN's first phase: stage one runs once on every
    CAV of the `every`-th frames under `data` and its proposals and keypoints (P0) are kept
    in memory (`samples`, one EgoSample per frame and ego, the source's values). A step's
    samples are their fused proposals plus jittered GT boxes as RoIs, all CAVs' keypoints
    moved into the ego frame."""

    name = "two"

    def __init__(
        self,
        data: Path,
        init: Path,
        roi: RoiHeadConfig | None = None,
        *,
        every: int = 1,
        log: Callable[[str], None] = print,
    ) -> None:
        if every < 1:
            raise ConfigError(f"stage two: every must be >= 1, got {every}")
        self.model, init_state = _stage_one_model(init, roi or RoiHeadConfig())
        head = self.model.roi_head
        assert head is not None
        self.module: nn.Module = head
        self.model.eval()
        frames = _frames(data, every)
        log(f"stage two: caching stage one on {len(frames)} frames of {data} (frozen {init})")
        self.samples: list[EgoSample] = []
        cpu, start = time.process_time(), time.monotonic()
        for i, (sc, fi) in enumerate(frames):
            self.samples += cache_frame(self.model, sc.read_frame(fi))
            if (i + 1) % 20 == 0 or i + 1 == len(frames):
                rate = (i + 1) / (time.monotonic() - start)
                log(
                    f"cache {i + 1}/{len(frames)} frames {rate:.2f} frames/s, "
                    f"ETA {(len(frames) - i - 1) / rate / 60:.1f} min"
                )
        self.setup_seconds = time.process_time() - cpu
        n_kpt = [len(c.xyz) for s in self.samples for c in s.caches] or [0]
        log(
            f"{len(self.samples)} samples; keypoints per CAV mean {np.mean(n_kpt):.0f} max "
            f"{max(n_kpt)}; cached in {(time.monotonic() - start) / 60:.1f} min"
        )
        for p in self.model.parameters():
            p.requires_grad_(p in set(head.parameters()))
        self.init, self.every = init, every
        self.towns = len({sc.path for sc, _ in frames})
        self.init_record = {k: v for k, v in init_state.items() if k not in _WEIGHTS}

    def prepare(self) -> None:
        self.model.eval()
        self.module.train()

    def loss(
        self,
        net: nn.Module,
        batch: list[EgoSample],
        *,
        kl_weight: float,
        generator: torch.Generator,
        rng: np.random.Generator,
        device: torch.device,
    ) -> tuple[Tensor, dict[str, float]]:
        head = self.model.roi_head
        assert head is not None
        rois, gts, xyzs, p0s = _batch(batch, head.config, rng)

        def cat(parts: Sequence[np.ndarray], dtype: torch.dtype | None = None) -> Tensor:
            return torch.from_numpy(np.concatenate(parts)).to(device, dtype)

        roi_t = cat(rois, torch.float32)
        roi_b = cat([np.full(len(r), b) for b, r in enumerate(rois)])
        k_b = cat([np.full(len(x), b) for b, x in enumerate(xyzs)])
        feats = head.keypoint_features(cat(p0s, torch.float32))
        res = net(roi_t, roi_b, cat(xyzs), feats, k_b, rng=rng)
        return head.loss(res, roi_t, roi_b, gts)

    def summary(self, m: dict[str, float]) -> str:
        return (
            f"iou {m['iou']:.4f}, reg {m['reg']:.4f}; {m['rois']:.0f} RoIs, "
            f"{m['positives']:.0f} positives per micro-batch"
        )

    def record(self) -> dict[str, Any]:
        """What the checkpoint keeps of this stage; towns_seen: the scenarios cached (a
        ListSource cannot know them)."""
        return {
            "towns_seen": self.towns,
            "stage_two": {"every": self.every, "samples": len(self.samples)},
            "init": {**self.init_record, "path": str(self.init)},
        }
