"""The evaluation loop behind `gevbev eval`: per-CAV inference, fusion, metrics, JSON, plots."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gevbev_core.data.opv2v import Opv2vScenario, list_scenarios
from gevbev_core.data.sample import CropRange, Sample, build_sample
from gevbev_core.data.types import ScenarioFrame
from gevbev_core.errors import ConfigError, DataFormatError
from gevbev_core.eval.frame import FrameMaps, frame_context
from gevbev_core.eval.metrics import Metrics
from gevbev_core.metrics.bootstrap import BOOTSTRAP_SAMPLES
from gevbev_core.model.gevbev import GevBEV, Prediction
from gevbev_core.model.sparse.voxelize import PointBatch
from gevbev_core.train.data import as_ego

__all__ = [
    "EVAL_SCORE_THRESHOLD",
    "LOC_NOISE_ROTATIONS",
    "LOC_NOISE_TRANSLATIONS",
    "cav_samples",
    "data_split",
    "evaluate",
    "frame_list",
    "iter_frames",
    "loc_noise_sweep",
    "predict_frame",
    "scenario_folders",
    "score_threshold_of",
]

#: The paper's localization-noise study: sigma 0..0.5 m and 0..1 deg, paired level by level.
LOC_NOISE_TRANSLATIONS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)
LOC_NOISE_ROTATIONS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
#: Stage-one score (sigmoid(cls)) above which boxes enter the evaluation's PR curves. The
#: nodes keep the model's own threshold (0.5); a PR curve cut there would lose its low-score
#: tail. OpenCOOD's configs use 0.2.
EVAL_SCORE_THRESHOLD = 0.2
#: OPV2V's split folder names (<root>/<split>/<scenario>).
_SPLITS = ("train", "validate", "test")


def _is_scenario(d: Path) -> bool:
    return any(c.is_dir() and any(f.stem.isdigit() for f in c.glob("*.yaml")) for c in d.iterdir())


def scenario_folders(data: Path) -> list[Path]:
    """Scenario folders of `data`: one scenario folder (CAV folders holding <frame>.yaml) or a
    split folder of them (sorted)."""
    # Not train.data.find_scenarios: it takes a split folder for a scenario, as scenario
    # folders hold data_protocol.yaml / hd_map.yaml next to the CAV folders.
    data = Path(data)
    if not data.is_dir():
        raise DataFormatError(f"{data}: no such folder (give a split or a scenario folder)")
    if _is_scenario(data):
        return [data]
    found = [p for p in list_scenarios(data) if _is_scenario(p)]
    if not found:
        raise DataFormatError(
            f"{data}: no OPV2V scenario folders inside (<scenario>/<cav>/<frame>.yaml)"
        )
    return found


def data_split(data: Path) -> str:
    """The split of the scenarios under `data` (a split or a scenario folder): the name of the
    folder holding them when it is "train", "validate" or "test" (OPV2V's layout, which
    `gevbev synth` writes), else "unknown"."""
    parents = {p.parent.name for p in scenario_folders(Path(data))}
    return parents.pop() if len(parents) == 1 and parents <= set(_SPLITS) else "unknown"


@contextmanager
def score_threshold_of(model: GevBEV, threshold: float | None) -> Iterator[float]:
    """The model's stage-one detector keeps boxes with sigmoid(cls) > threshold while the
    block runs (None: its own); yields the threshold in force."""
    head = model.det_head
    old = head.config
    if threshold is None:
        yield old.score_threshold
        return
    head.config = dataclasses.replace(old, score_threshold=float(threshold))
    try:
        yield head.config.score_threshold
    finally:
        head.config = old


def cav_samples(frame: ScenarioFrame, model: GevBEV) -> list[Sample]:
    """Each CAV's own cloud as a single-CAV sample in its own sensor frame (frame.cavs order),
    with free space as the model's config says and no geometric augmentation (as training
    builds its samples: build_sample with that CAV as the ego, cropped to its own range)."""
    fs = model.config.free_space
    return [build_sample(as_ego(frame, c.cav_id), cavs=1, free_space=fs) for c in frame.cavs]


def predict_frame(model: GevBEV, frame: ScenarioFrame) -> list[Prediction]:
    """One Prediction per CAV of the frame (frame.cavs order), the CAVs batched in one
    PointBatch; fields and boxes in each CAV's sensor frame."""
    samples = cav_samples(frame, model)
    device = next(model.parameters()).device
    points = PointBatch.from_clouds([(s.points, s.intensity) for s in samples], device)
    return model.predict(points, [c.points.frame_id for c in frame.cavs])


@contextmanager
def _torch_threads(n: int | None) -> Iterator[None]:
    if n is None:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def frame_list(
    data: Path, max_frames: int | None = None, every: int = 1
) -> list[tuple[int, Opv2vScenario, int]]:
    """(scenario number, scenario, frame index) of every `every`-th frame of each scenario
    under `data` (a split or one scenario folder), scenarios in sorted order; the first
    max_frames of those when given."""
    if every < 1:
        raise ConfigError(f"every must be >= 1 (every k-th frame of each scenario), got {every}")
    if max_frames is not None and max_frames < 1:
        raise ConfigError(f"max_frames must be >= 1 or None, got {max_frames}")
    out = []
    for si, sdir in enumerate(scenario_folders(data)):
        sc = Opv2vScenario(sdir)
        out += [(si, sc, fi) for fi in sc.frame_indices[::every]]
    return out if max_frames is None else out[:max_frames]


def iter_frames(
    frames: Sequence[tuple[int, Opv2vScenario, int]],
    *,
    threads: int | None,
    progress: bool,
    desc: str,
) -> Iterator[tuple[int, Opv2vScenario, int]]:
    """Yield `frames` (frame_list) with torch at `threads` threads (None: as it is) while
    the loop runs and, with progress, a bar (rate, ETA) that advances after each frame."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(frames), unit="frame", desc=desc, dynamic_ncols=True)
    try:
        with _torch_threads(threads):
            for item in frames:
                yield item
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()


def _run(
    data: Path,
    model: GevBEV,
    levels: Sequence[tuple[float, float]],
    *,
    res: float,
    max_frames: int | None,
    every: int,
    plots_dir: Path | None,
    progress: bool,
    seed: int,
    threads: int | None,
    score_threshold: float | None,
    bootstrap: int,
) -> tuple[list[Metrics], dict[str, float], int, float]:
    """Meters per noise level, stages' seconds, frames and the stage-one score threshold in
    force; each frame is predicted once and fused once per level (the per-CAV predictions do
    not depend on the poses)."""
    if res <= 0:
        raise ConfigError(f"evaluate: res must be > 0, got {res}")
    for t, r in levels:
        if t < 0 or r < 0:
            raise ConfigError(f"evaluate: loc_noise sigmas must be >= 0, got ({t}, {r})")
    if score_threshold is not None and not 0.0 <= score_threshold < 1.0:
        raise ConfigError(f"evaluate: score_threshold must be in [0, 1), got {score_threshold}")
    if bootstrap < 0:
        raise ConfigError(f"evaluate: bootstrap must be >= 0 (0: no intervals), got {bootstrap}")
    frames = frame_list(data, max_frames, every)
    meters = [Metrics() for _ in levels]
    stages = dict.fromkeys(("load", "model", "maps", "metrics", "plots"), 0.0)
    refine = model.roi_head.refine if model.roi_head is not None else None
    plotted: set[int] = set()
    with score_threshold_of(model, score_threshold) as thr:
        for si, scenario, fi in iter_frames(
            frames, threads=threads, progress=progress, desc="eval"
        ):
            t0 = time.perf_counter()
            frame = scenario.read_frame(fi)
            t1 = time.perf_counter()
            preds = predict_frame(model, frame)
            t2 = time.perf_counter()
            stages["load"] += t1 - t0
            stages["model"] += t2 - t1
            ctx = frame_context(frame, preds, res, CropRange(), refine)
            stages["maps"] += time.perf_counter() - t2
            for level, meter in zip(levels, meters, strict=True):
                t3 = time.perf_counter()
                rng = np.random.default_rng([seed, si, fi])
                maps = ctx.maps(level, rng)
                t4 = time.perf_counter()
                meter.add(maps)
                t5 = time.perf_counter()
                stages["maps"] += t4 - t3
                stages["metrics"] += t5 - t4
                if plots_dir is not None and len(levels) == 1 and si not in plotted:
                    _plot_frame(maps, plots_dir)
                    plotted.add(si)
                    stages["plots"] += time.perf_counter() - t5
    return meters, stages, len(frames), thr


def _plot_frame(maps: FrameMaps, plots_dir: Path) -> None:
    from gevbev_core.eval.plots import plot_frame

    for kind in ("fused", "ego_only"):
        plot_frame(maps, plots_dir, kind=kind)


def _seconds(stages: dict[str, float], frames: int, total: float) -> dict[str, Any]:
    return {
        "total": total,
        "per_frame": total / frames if frames else None,
        "stages": dict(stages),
    }


def evaluate(
    data: Path,
    model: GevBEV,
    *,
    res: float = 0.4,
    max_frames: int | None = None,
    every: int = 1,
    loc_noise: tuple[float, float] = (0.0, 0.0),
    plots_dir: Path | None = None,
    progress: bool = True,
    seed: int = 0,
    threads: int | None = 1,
    score_threshold: float | None = EVAL_SCORE_THRESHOLD,
    bootstrap: int = BOOTSTRAP_SAMPLES,
) -> dict[str, Any]:
    """Evaluate `model` on every frame of the scenarios under `data` (a split or a scenario
    folder; every `every`-th frame of each scenario, at most max_frames frames in all): the
    JSON of `gevbev eval`.

    Per frame: the model runs once per CAV on its own cloud (predict_frame); ego-only and
    fused maps on GridSpec.centered(50, res) in the ego's sensor frame (frame_maps); metrics
    accumulated over frames (Metrics: pooled IoU_all / IoU_obs in %, calibration, AP@0.3 /
    0.5 / 0.7 in % of late-fused and of the ego's boxes, JIoU). loc_noise = (sigma m,
    sigma deg) perturbs the cooperative CAVs' poses used by the fusion (noise seeded by
    (seed, scenario, frame)). plots_dir: figures of the first frame of each scenario and the
    calibration plot. threads: torch threads during the run, restored afterwards (None: leave
    torch's setting). 1 by default: on the shared 2-core machine 2 threads made the model
    15x slower (16 s instead of 1 s per 64-beam 3-CAV frame). score_threshold: stage-one
    boxes with sigmoid(cls) above it enter the PR curves (None: the model's own, 0.5);
    bootstrap: resampled sets of frames behind the 95 % intervals (0: none).

    Top-level keys: variant, split (data_split), frames, res, loc_noise, road / object
    {iou_all, iou_obs, calibration_offset, calibration_offset_weighted, iou_all_frame_mean,
    iou_obs_frame_mean, iou_all_ceiling, iou_all_ci95, iou_obs_ci95}, detection {ap30, ap50,
    ap70 (= global), global, opencood_default, ap30_ci95, ap50_ci95, ap70_ci95; stage_one,
    stage_two with a RoI head}, calibration (curves), jiou, iou_frame_mean, ego_only (the
    same per-map keys), protocol (how each figure is made), seconds.
    """
    start = time.perf_counter()
    split = data_split(Path(data))
    meters, stages, n, thr = _run(
        data,
        model,
        [loc_noise],
        res=res,
        max_frames=max_frames,
        every=every,
        plots_dir=plots_dir,
        progress=progress,
        seed=seed,
        threads=threads,
        score_threshold=score_threshold,
        bootstrap=bootstrap,
    )
    if plots_dir is not None:
        from gevbev_core.eval.plots import plot_calibration

        t = time.perf_counter()
        plot_calibration(meters[0], Path(plots_dir) / "calibration.png")
        stages["plots"] += time.perf_counter() - t
    total = time.perf_counter() - start
    return meters[0].result(
        variant=model.config.variant,
        res=res,
        loc_noise=loc_noise,
        seconds=_seconds(stages, n, total),
        split=split,
        score_threshold=thr,
        bootstrap=bootstrap,
    )


def loc_noise_sweep(
    data: Path,
    model: GevBEV,
    translations: Sequence[float] = LOC_NOISE_TRANSLATIONS,
    rotations: Sequence[float] = LOC_NOISE_ROTATIONS,
    *,
    res: float = 0.4,
    max_frames: int | None = None,
    every: int = 1,
    plots_dir: Path | None = None,
    progress: bool = True,
    seed: int = 0,
    threads: int | None = 1,
    score_threshold: float | None = EVAL_SCORE_THRESHOLD,
    bootstrap: int = BOOTSTRAP_SAMPLES,
) -> list[dict[str, Any]]:
    """evaluate() at the noise levels (translations[i] m, rotations[i] deg), paired level by
    level as in the paper's localization-noise study; one result dict per level. Each frame is
    predicted once for all levels. plots_dir: loc_noise.png (IoU_all per layer vs noise)."""
    if len(translations) != len(rotations) or not translations:
        raise ConfigError(
            f"loc_noise_sweep: give as many translations ({len(translations)}) as rotations "
            f"({len(rotations)}), at least one"
        )
    levels = [(float(t), float(r)) for t, r in zip(translations, rotations, strict=True)]
    start = time.perf_counter()
    split = data_split(Path(data))
    meters, stages, n, thr = _run(
        data,
        model,
        levels,
        res=res,
        max_frames=max_frames,
        every=every,
        plots_dir=None,
        progress=progress,
        seed=seed,
        threads=threads,
        score_threshold=score_threshold,
        bootstrap=bootstrap,
    )
    total = time.perf_counter() - start
    results = [
        m.result(
            variant=model.config.variant,
            res=res,
            loc_noise=level,
            seconds=_seconds(stages, n, total),
            split=split,
            score_threshold=thr,
            bootstrap=bootstrap,
        )
        for m, level in zip(meters, levels, strict=True)
    ]
    if plots_dir is not None:
        from gevbev_core.eval.plots import plot_loc_noise

        plot_loc_noise(results, Path(plots_dir) / "loc_noise.png")
    return results
