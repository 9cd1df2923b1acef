"""Inference on raw clouds: what a CAV runs per LiDAR sweep (free space, crop, the model)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from gevbev_core.data.augment import free_space_points
from gevbev_core.data.sample import CropRange
from gevbev_core.data.types import PointCloud
from gevbev_core.model.gevbev import GevBEV, Prediction
from gevbev_core.model.sparse.voxelize import PointBatch

__all__ = ["CloudStats", "Perception"]


@dataclass(frozen=True)
class CloudStats:
    """What preparing one cloud dropped: non-finite points, points outside the range."""

    points_in: int
    non_finite: int
    out_of_range: int
    free_space_added: int


@dataclass
class Perception:
    """A trained GevBEV on one device: infer(clouds) -> one Prediction per cloud."""

    model: GevBEV
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    crop: CropRange = field(default_factory=CropRange)

    @staticmethod
    def from_checkpoint(
        path: Path, device: str = "cpu", threads: int = 0, head_precision: str = "fp32"
    ) -> Perception:
        """Load `path` for inference; head_precision: GevBEV.set_head_precision."""
        from gevbev_core.model.checkpoint import load_checkpoint

        if threads > 0:
            torch.set_num_threads(threads)
        dev = torch.device(device)
        model, _ = load_checkpoint(path, dev)
        model.set_head_precision(head_precision)
        return Perception(model.eval(), dev)

    def prepare(self, cloud: PointCloud) -> tuple[np.ndarray, np.ndarray, CloudStats]:
        """xyz float32[N, 3], intensity float32[N] ready for the model, and what was dropped.

        Non-finite points are dropped (a NaN-filled cloud becomes empty, not an error),
        intensities are clipped to [0, 1], free-space points are added (if the model was
        trained with them) and everything is cropped to the model's range.
        """
        xyz, inten = cloud.xyz, cloud.intensity
        finite = np.isfinite(xyz).all(axis=1) & np.isfinite(inten)
        xyz, inten = xyz[finite], np.clip(inten[finite], 0.0, 1.0)
        fs_cfg = self.model.config.free_space
        n_fs = 0
        if fs_cfg is not None and len(xyz):
            fs = free_space_points(xyz, fs_cfg)
            n_fs = len(fs)
            xyz = np.concatenate([xyz, fs])
            inten = np.concatenate([inten, np.full(n_fs, -1.0, np.float32)])
        keep = self.crop.contains(xyz)
        stats = CloudStats(len(cloud), int((~finite).sum()), int((~keep).sum()), n_fs)
        return (
            np.ascontiguousarray(xyz[keep], np.float32),
            np.ascontiguousarray(inten[keep], np.float32),
            stats,
        )

    def infer(self, clouds: Sequence[PointCloud]) -> list[Prediction]:
        """One Prediction per cloud, each in its cloud's frame (batched in one forward pass)."""
        return self.infer_with_stats(clouds)[0]

    def infer_with_stats(
        self, clouds: Sequence[PointCloud]
    ) -> tuple[list[Prediction], list[CloudStats]]:
        """infer() and, per cloud, what preparing it dropped (for a node's counters)."""
        prepared = [self.prepare(c) for c in clouds]
        xyz = (
            np.concatenate([p[0] for p in prepared]) if prepared else np.zeros((0, 3), np.float32)
        )
        inten = np.concatenate([p[1] for p in prepared]) if prepared else np.zeros(0, np.float32)
        batch = np.concatenate([np.full(len(p[0]), b, np.int64) for b, p in enumerate(prepared)])
        points = PointBatch(
            torch.from_numpy(xyz).to(self.device),
            torch.from_numpy(inten).to(self.device),
            torch.from_numpy(batch).to(self.device),
            max(1, len(clouds)),
        )
        predictions = self.model.predict(points, [c.frame_id for c in clouds])
        return predictions, [p[2] for p in prepared]
