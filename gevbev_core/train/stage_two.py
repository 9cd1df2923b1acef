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

from gevbev_core.data.opv2v import Opv2vScenario
from gevbev_core.data.sample import CropRange, build_sample
from gevbev_core.data.types import ScenarioFrame
from gevbev_core.errors import ConfigError
from gevbev_core.model.det_head import late_fusion
from gevbev_core.model.gevbev import GevBEV
from gevbev_core.model.keypoints import keypoint_rows
from gevbev_core.model.roi_head import RoiHeadConfig
from gevbev_core.model.voxelize import PointBatch
from gevbev_core.train.data import as_ego, find_scenarios
from gevbev_core.train.loop import (
    OptimSettings,
    adamw_multistep,
    load_checkpoint,
    save_checkpoint,
)

__all__ = ["CavCache", "EgoSample", "StageTwoConfig", "cache_frame", "train_stage_two"]

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]


@dataclass(frozen=True, kw_only=True)
class StageTwoConfig(OptimSettings):
    """Optimisation of the RoI head (AdamW as stage one; lr x 0.1 at the milestones)."""

    steps: int = 2000
    batch_size: int = 4
    milestones: tuple[float, ...] = (0.6, 0.9)
    log_every: int = 100
    every: int = 1  # every k-th frame of each scenario

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.lr <= 0 or self.every < 1:
            raise ConfigError("StageTwoConfig: need steps, batch_size, every >= 1 and lr > 0")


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
        xyz, p0, real = model.keypoint_candidates(feats, points, b)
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
        caches[s.cav_ids[0]] = CavCache(
            det.boxes, det.scores, xyz_np[rows], p0.numpy()[rows].astype(np.float16)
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


def train_stage_two(
    data: Path,
    init: Path,
    out: Path,
    config: StageTwoConfig,
    roi: RoiHeadConfig | None = None,
    *,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train the RoI head on the frames under `data` with the stage one of checkpoint `init`
    frozen (eval mode); write the whole model (stage one + RoI head) to `out`.

    Phase 1 runs stage one once per CAV-frame and keeps proposals and keypoints (P0) in
    memory; phase 2 trains on (frame, ego) samples: fused proposals plus jittered GT boxes as
    RoIs, all CAVs' keypoints moved into the ego frame. Returns {"steps", "history", ...}.
    """
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    model, init_state = _stage_one_model(init, roi or RoiHeadConfig())
    head = model.roi_head
    assert head is not None
    model.eval()
    frames = _frames(data, config.every)
    log(f"stage two: caching stage one on {len(frames)} frames of {data} (frozen {init})")
    samples: list[EgoSample] = []
    start = time.monotonic()
    for i, (sc, fi) in enumerate(frames):
        samples += cache_frame(model, sc.read_frame(fi))
        if (i + 1) % 20 == 0 or i + 1 == len(frames):
            el = time.monotonic() - start
            rate = (i + 1) / el
            log(
                f"cache {i + 1}/{len(frames)} frames {rate:.2f} frames/s, "
                f"ETA {(len(frames) - i - 1) / rate / 60:.1f} min"
            )
    cache_s = time.monotonic() - start
    n_kpt = [len(c.xyz) for s in samples for c in s.caches]
    log(
        f"{len(samples)} samples; keypoints per CAV mean {np.mean(n_kpt):.0f} "
        f"max {max(n_kpt)}; cached in {cache_s / 60:.1f} min"
    )
    params = list(head.parameters())
    optimizer, scheduler = adamw_multistep(params, config, config.steps)
    rng = np.random.default_rng(config.seed)
    head.train()
    history: list[dict[str, float]] = []
    sums: dict[str, float] = {}
    count, t0 = 0, time.monotonic()
    for step in range(1, config.steps + 1):
        pick = rng.choice(len(samples), min(config.batch_size, len(samples)), replace=False)
        rois, gts, xyzs, p0s = _batch([samples[i] for i in pick], head.config, rng)
        roi_t = torch.from_numpy(np.concatenate(rois)).float()
        roi_b = torch.from_numpy(np.concatenate([np.full(len(r), b) for b, r in enumerate(rois)]))
        xyz_t = torch.from_numpy(np.concatenate(xyzs))
        k_b = torch.from_numpy(np.concatenate([np.full(len(x), b) for b, x in enumerate(xyzs)]))
        feats = head.keypoint_features(torch.from_numpy(np.concatenate(p0s)).float())
        res = head(roi_t, roi_b, xyz_t, feats, k_b, rng=rng)
        loss, terms = head.loss(res, roi_t, roi_b, gts)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        optimizer.step()
        scheduler.step()
        for k, v in {"loss": float(loss.detach()), **terms}.items():
            sums[k] = sums.get(k, 0.0) + v
        count += 1
        if step % config.log_every == 0 or step == config.steps:
            mean = {k: v / count for k, v in sums.items()}
            history.append({"step": step, **mean})
            rate = step / (time.monotonic() - t0)
            log(
                f"step {step}/{config.steps} lr {scheduler.get_last_lr()[0]:.1e} loss "
                f"{mean['loss']:.4f} (iou {mean['iou']:.4f}, reg {mean['reg']:.4f}; "
                f"{mean['rois']:.0f} RoIs, {mean['positives']:.0f} positives per step) "
                f"{rate:.1f} steps/s, ETA {(config.steps - step) / rate / 60:.1f} min"
            )
            sums, count = {}, 0
    model.eval()
    train_s = time.monotonic() - t0
    save_checkpoint(
        out,
        {
            "model_config": model.config.to_dict(),
            "model": model.state_dict(),
            # Stage one's record, so the file tells how its frozen part was trained.
            **{k: init_state.get(k) for k in ("train_config", "step", "items", "history")},
            "stage_two": {
                "init": str(init),
                "config": dataclasses.asdict(config),
                "history": history,
                "samples": len(samples),
                "cache_seconds": cache_s,
                "train_seconds": train_s,
            },
        },
    )
    log(f"stage two done: {config.steps} steps in {train_s / 60:.1f} min -> {out}")
    return {"steps": config.steps, "history": history, "samples": len(samples)}
