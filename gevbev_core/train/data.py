"""Training / evaluation items: one CAV's cloud of one frame as a model sample, with targets."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from gevbev_core.data.augment import GeometricConfig, augment_geometric
from gevbev_core.data.opv2v import Opv2vScenario, list_scenarios
from gevbev_core.data.sample import Sample, build_sample
from gevbev_core.data.types import ScenarioFrame
from gevbev_core.errors import DataFormatError
from gevbev_core.model.gevbev import ModelConfig, TargetBatch
from gevbev_core.model.heads.targets import Targets, object_targets, road_targets
from gevbev_core.model.sparse.voxelize import PointBatch

__all__ = [
    "Item",
    "TrainSample",
    "as_ego",
    "collate",
    "find_scenarios",
    "frame_sample",
    "list_items",
    "load_item",
]


@dataclass(frozen=True)
class Item:
    """One training unit: CAV `cav_id`'s LiDAR at `frame_index` of a scenario folder."""

    scenario_dir: Path
    frame_index: int
    cav_id: str


@dataclass(frozen=True)
class TrainSample:
    sample: Sample
    road: Targets
    object: Targets


def find_scenarios(data: Path) -> list[Path]:
    """Scenario folders of `data`: a split folder of scenarios, or one scenario folder."""
    data = Path(data)
    if not data.is_dir():
        raise DataFormatError(f"{data}: no such folder (give a split or a scenario folder)")
    if any(p.is_dir() and any(p.glob("[0-9]*.yaml")) for p in data.iterdir()):
        return [data]  # CAV folders with <frame>.yaml inside: a scenario folder
    scenarios = [p for p in list_scenarios(data) if any(p.glob("*/[0-9]*.yaml"))]
    if not scenarios:
        raise DataFormatError(f"{data}: no OPV2V scenario folders (<scenario>/<cav>/<ts>.yaml)")
    return scenarios


def list_items(data: Path, *, every_cav: bool = True) -> list[Item]:
    """All (scenario, frame, CAV) items; every_cav False: the ego's only."""
    items = []
    for scenario_dir in find_scenarios(data):
        scenario = Opv2vScenario(scenario_dir)
        for index in scenario.frame_indices:
            cavs = scenario.cav_ids if every_cav else scenario.cav_ids[:1]
            items += [
                Item(scenario_dir, index, c)
                for c in cavs
                if index in scenario.cav_frame_indices(c)
            ]
    return items


@functools.lru_cache(maxsize=64)
def _scenario(path: Path) -> Opv2vScenario:
    """The scenario's file index, listed once per process instead of once per item."""
    return Opv2vScenario(path)


def as_ego(frame: ScenarioFrame, cav_id: str) -> ScenarioFrame:
    """The same frame with `cav_id` first (the ego of build_sample)."""
    first = [c for c in frame.cavs if c.cav_id == cav_id]
    if not first:
        raise DataFormatError(f"{frame.scenario}/{frame.frame_index}: no CAV {cav_id!r}")
    rest = [c for c in frame.cavs if c.cav_id != cav_id]
    return ScenarioFrame(frame.scenario, frame.frame_index, frame.stamp_ns, (*first, *rest))


def frame_sample(
    frame: ScenarioFrame,
    cav_id: str,
    config: ModelConfig,
    rng: np.random.Generator,
    *,
    augment: bool,
    geometric: GeometricConfig | None = None,
) -> TrainSample:
    """The single-CAV sample of CAV `cav_id` in `frame` (free space per the config), augmented
    when training, with its road and object targets. GT boxes are every vehicle any CAV sees
    (the ego's own vehicle removed)."""
    sample = build_sample(
        as_ego(frame, cav_id), cavs=1, free_space=config.free_space, gt_from_all_cavs=True
    )
    if augment:
        sample, _ = augment_geometric(sample, rng, geometric or GeometricConfig())
    return TrainSample(sample, road_targets(sample, rng), object_targets(sample, rng))


def load_item(
    item: Item,
    config: ModelConfig,
    rng: np.random.Generator,
    *,
    augment: bool,
    geometric: GeometricConfig | None = None,
) -> TrainSample:
    """frame_sample of `item`, read from its scenario folder."""
    frame = _scenario(item.scenario_dir).read_frame(item.frame_index)
    return frame_sample(frame, item.cav_id, config, rng, augment=augment, geometric=geometric)


def collate(
    samples: Sequence[TrainSample], device: torch.device | str = "cpu"
) -> tuple[PointBatch, TargetBatch]:
    """Stack samples into the model's input and targets (batch index = position)."""
    xyz = np.concatenate([s.sample.points for s in samples])
    intensity = np.concatenate([s.sample.intensity for s in samples])
    batch = np.concatenate([np.full(len(s.sample), b) for b, s in enumerate(samples)])

    def layer(name: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        tg = [getattr(s, name) for s in samples]
        xy = np.concatenate([t.xy for t in tg]).astype(np.float32)
        labels = np.concatenate([t.labels for t in tg]).astype(np.int64)
        idx = np.concatenate([np.full(len(t), b) for b, t in enumerate(tg)])
        return (
            torch.from_numpy(xy).to(device),
            torch.from_numpy(labels).to(device),
            torch.from_numpy(idx.astype(np.int64)).to(device),
        )

    road, obj = layer("road"), layer("object")
    points = PointBatch(
        torch.from_numpy(xyz).to(device),
        torch.from_numpy(intensity).to(device),
        torch.from_numpy(batch.astype(np.int64)).to(device),
        len(samples),
    )
    targets = TargetBatch(
        *road,
        *obj,
        gt_boxes=[s.sample.boxes.data for s in samples],
        gt_num_points=[s.sample.box_num_points for s in samples],
    )
    return points, targets
