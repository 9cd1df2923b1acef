"""One evaluated frame: GT on the grid, ego-only and fused maps and boxes in the ego frame."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gevbev_core.boxes.ego import drop_ego, ego_box, ego_cells
from gevbev_core.cooperative.outcome import Refiner, fuse_boxes
from gevbev_core.cpm.select import StageTwoShare
from gevbev_core.data.sample import CropRange, build_sample
from gevbev_core.data.types import GridSpec, ScenarioFrame
from gevbev_core.eval.fuse import CavDraw, LayerMap, draw_cav, fuse_draws
from gevbev_core.eval.grids import eval_grid, object_gt, road_gt
from gevbev_core.model.gevbev import Prediction
from gevbev_core.model.heads.keypoints import Keypoints

__all__ = ["FrameContext", "FrameMaps", "MapSet", "frame_context", "frame_maps"]

B = NDArray[np.bool_]
F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
LAYERS = ("road", "object")


@dataclass(frozen=True)
class MapSet:
    """The maps and boxes of one way of perceiving (ego-only or fused), ego frame.

    road / object: LayerMap over the grid's cells (row-major); boxes float64[K, 7] and
    scores float64[K] (highest first) inside the evaluation range: the stage-two boxes when
    the model has stage two, and then stage_one_boxes / stage_one_scores are its input
    (the stage-one boxes, late-fused for the fused map), else None.
    """

    road: LayerMap
    object: LayerMap
    boxes: F64
    scores: F64
    stage_one_boxes: F64 | None = None
    stage_one_scores: F64 | None = None

    def layer(self, name: str) -> LayerMap:
        if name not in LAYERS:
            raise ValueError(f"MapSet.layer: unknown layer {name!r} (use one of {LAYERS})")
        m: LayerMap = getattr(self, name)
        return m


@dataclass(frozen=True)
class FrameMaps:
    """One frame, everything in the ego's sensor frame `frame_id` on `grid` (M cells).

    road_gt / road_valid / object_gt bool[M]: GT and the cells evaluated for road (objects:
    all cells but the ego's footprint); gt_boxes float64[G, 7] (every CAV's visible vehicles,
    the ego's own removed, centres inside the range); ego_box float64[7]: the ego vehicle's box
    (boxes.ego.ego_box), ego_cells bool[M]: the cells whose centre lies in it (excluded from
    the object layer's scores, prediction and GT alike); points float32[N, 3] and cav_index
    int64[N]: all CAVs' real points where the fusion believes them; t_ego_from_cav
    float64[K, 4, 4] the transforms the fusion used (localization noise included).
    """

    scenario: str
    frame_index: int
    frame_id: str
    cav_ids: tuple[str, ...]
    grid: GridSpec
    road_gt: B
    road_valid: B
    object_gt: B
    gt_boxes: F64
    ego_box: F64
    ego_cells: B
    ego_only: MapSet
    fused: MapSet
    points: F32
    cav_index: NDArray[np.int64]
    t_ego_from_cav: F64
    loc_noise: tuple[float, float]

    def maps(self, kind: str) -> MapSet:
        if kind not in ("ego_only", "fused"):
            raise ValueError(f"FrameMaps.maps: kind must be 'ego_only' or 'fused', got {kind!r}")
        m: MapSet = getattr(self, kind)
        return m


@dataclass(frozen=True)
class FrameContext:
    """What of a frame does not depend on the localization noise: the predictions, the grid,
    the road GT, the ego's box and footprint cells, the ego's draws and ego-only maps
    (frame_context). maps() adds the rest."""

    frame: ScenarioFrame
    predictions: tuple[Prediction, ...]
    grid: GridSpec
    cells: F64
    road_gt: B
    road_valid: B
    ego_box: F64
    ego_cells: B
    ego_draws: dict[str, CavDraw]
    ego_only: MapSet
    crop: CropRange
    refine: Refiner | None = None

    def maps(self, loc_noise: tuple[float, float], rng: np.random.Generator | None) -> FrameMaps:
        """The frame's FrameMaps with the cooperative poses perturbed by loc_noise (m, deg)."""
        frame, preds = self.frame, self.predictions
        noisy = loc_noise[0] > 0 or loc_noise[1] > 0
        # One call gives the TRUE GT boxes and the transforms the fusion believes: build_sample
        # perturbs only the cooperative CAVs' poses (OpenCOOD's x, y, yaw model), never the GT.
        truth = build_sample(
            frame, loc_noise=loc_noise, rng=rng if noisy else None, crop=self.crop
        )
        tfs = truth.t_ego_from_cav
        layers: dict[str, LayerMap] = {}
        for name in LAYERS:
            draws = [self.ego_draws[name]]
            draws += [
                draw_cav(getattr(p, name), self.cells, np.linalg.inv(t))
                for p, t in zip(preds[1:], tfs[1:], strict=True)
            ]
            layers[name] = fuse_draws(draws)
        # late fusion and stage two as the ego_node does them, the ego's own car dropped from
        # every CAV's boxes as received and from the refined ones (boxes.ego)
        shares = [
            (StageTwoShare(p.detections.boxes, p.detections.scores, p.keypoints), t)
            for p, t in zip(preds, tfs, strict=True)
        ]
        boxes = fuse_boxes(shares, truth.frame_id, self.refine, ego=self.ego_box)
        s1 = (boxes.stage_one_boxes, boxes.stage_one_scores)
        return FrameMaps(
            scenario=frame.scenario,
            frame_index=frame.frame_index,
            frame_id=truth.frame_id,
            cav_ids=truth.cav_ids,
            grid=self.grid,
            road_gt=self.road_gt,
            road_valid=self.road_valid,
            object_gt=object_gt(truth.boxes.data, self.grid),
            gt_boxes=truth.boxes.data,
            ego_box=self.ego_box,
            ego_cells=self.ego_cells,
            ego_only=self.ego_only,
            fused=MapSet(
                layers["road"],
                layers["object"],
                *_in_range(self.crop, boxes.boxes, boxes.scores),
                *(_in_range(self.crop, *s1) if self.refine is not None else (None, None)),
            ),
            points=truth.points,
            cav_index=truth.cav_index,
            t_ego_from_cav=tfs,
            loc_noise=(float(loc_noise[0]), float(loc_noise[1])),
        )


def _box_stages(
    road: LayerMap,
    obj: LayerMap,
    boxes: F64,
    scores: F64,
    *,
    keypoints: Sequence[Keypoints],
    refine: Refiner | None,
    crop: CropRange,
    frame_id: str,
    ego: F64,
) -> MapSet:
    """MapSet of the stage-one boxes, refined by stage two when there is a refiner (keypoints:
    the contributing CAVs', already in frame_id). Boxes that are the ego's car (boxes.ego) are
    dropped before and after stage two."""
    boxes, scores = drop_ego(boxes, scores, ego)
    s1 = _in_range(crop, boxes, scores)
    if refine is None:
        return MapSet(road, obj, *s1)
    if not keypoints:  # stage two without keypoints keeps the stage-one boxes
        return MapSet(road, obj, *s1, *s1)
    kp = Keypoints.concat(keypoints, frame_id, keypoints[0].channels)
    refined = refine(boxes, scores, kp)
    s2 = drop_ego(refined.boxes, refined.scores, ego)
    return MapSet(road, obj, *_in_range(crop, *s2), *s1)


def _in_range(crop: CropRange, boxes: F64, scores: F64) -> tuple[F64, F64]:
    # The GT keeps boxes whose centre is in the crop's x, y range; detections alike, so that
    # cooperative boxes beyond the ego's range are not counted as false positives.
    b = np.asarray(boxes, np.float64).reshape(-1, 7)
    s = np.asarray(scores, np.float64).reshape(-1)
    keep = crop.contains_xy(b)
    return b[keep], s[keep]


def frame_context(
    frame: ScenarioFrame,
    predictions: Sequence[Prediction],
    res: float,
    crop: CropRange,
    refine: Refiner | None = None,
) -> FrameContext:
    """FrameContext of one frame and one Prediction per CAV (see frame_maps); refine: stage
    two (RoiHead.refine) applied to the ego's and to the late-fused boxes."""
    cav_fids = [c.points.frame_id for c in frame.cavs]
    pred_fids = [p.frame_id for p in predictions]
    if pred_fids != cav_fids:
        raise ValueError(
            f"{frame.scenario}/{frame.frame_index}: predictions are for {pred_fids}, the frame "
            f"has CAVs {cav_fids} (give one Prediction per CAV, in frame order)"
        )
    grid = eval_grid(res)
    cells = grid.cell_centers()
    gt, valid = road_gt(frame.ego.road, grid)
    own = ego_box(frame)
    ego = predictions[0]
    eye = np.eye(4)
    draws = {name: draw_cav(getattr(ego, name), cells, eye) for name in LAYERS}
    ego_only = _box_stages(
        fuse_draws([draws["road"]]),
        fuse_draws([draws["object"]]),
        ego.detections.boxes,
        ego.detections.scores,
        keypoints=[ego.keypoints] if ego.keypoints is not None else [],
        refine=refine,
        crop=crop,
        frame_id=ego.frame_id,
        ego=own,
    )
    return FrameContext(
        frame,
        tuple(predictions),
        grid,
        cells,
        gt,
        valid,
        own,
        ego_cells(cells, own),
        draws,
        ego_only,
        crop,
        refine,
    )


def frame_maps(
    frame: ScenarioFrame,
    predictions: Sequence[Prediction],
    *,
    res: float = 0.4,
    loc_noise: tuple[float, float] = (0.0, 0.0),
    rng: np.random.Generator | None = None,
    crop: CropRange | None = None,
) -> FrameMaps:
    """Ego-only and fused maps of one frame from one Prediction per CAV (frame.cavs order,
    each in its own sensor frame), on eval_grid(res) in the ego's sensor frame.

    Ego-only: the ego's fields at the cell centres, the ego's boxes. Fused: each CAV's field
    at the cell centres moved into its frame with inv(T_ego_from_cav), evidence summed
    (fuse_draws); boxes late-fused (late_fusion) into the ego frame, the ego's own car
    dropped from every CAV's boxes (boxes.ego). loc_noise (m, deg):
    Gaussian x, y and yaw errors of the cooperative CAVs' poses used for these transforms
    (needs rng). Boxes (GT and predicted) count when their centre is inside `crop` (default:
    the paper's +-50 m).
    """
    if (loc_noise[0] > 0 or loc_noise[1] > 0) and rng is None:
        raise ValueError("frame_maps: loc_noise > 0 needs rng (a numpy Generator)")
    return frame_context(frame, predictions, res, crop or CropRange()).maps(loc_noise, rng)
