"""Evaluation pipeline of `gevbev eval`: GT on the grid, ego-only / fused maps, metrics, plots."""

from gevbev_core.eval.frame import FrameContext, FrameMaps, MapSet, frame_context, frame_maps
from gevbev_core.eval.fuse import CavDraw, LayerMap, draw_cav, fuse_draws, layer_map
from gevbev_core.eval.grids import EVAL_EXTENT, eval_grid, object_gt, road_gt, sample_raster
from gevbev_core.eval.metrics import JIOU_MATCH_IOU, KindMeters, Metrics, jiou_pairs
from gevbev_core.eval.run import (
    EVAL_SCORE_THRESHOLD,
    LOC_NOISE_ROTATIONS,
    LOC_NOISE_TRANSLATIONS,
    cav_samples,
    data_split,
    evaluate,
    loc_noise_sweep,
    predict_frame,
    scenario_folders,
    score_threshold_of,
)

__all__ = [
    "EVAL_EXTENT",
    "EVAL_SCORE_THRESHOLD",
    "JIOU_MATCH_IOU",
    "LOC_NOISE_ROTATIONS",
    "LOC_NOISE_TRANSLATIONS",
    "CavDraw",
    "FrameContext",
    "FrameMaps",
    "KindMeters",
    "LayerMap",
    "MapSet",
    "Metrics",
    "cav_samples",
    "data_split",
    "draw_cav",
    "eval_grid",
    "evaluate",
    "frame_context",
    "frame_maps",
    "fuse_draws",
    "jiou_pairs",
    "layer_map",
    "loc_noise_sweep",
    "object_gt",
    "predict_frame",
    "road_gt",
    "sample_raster",
    "scenario_folders",
    "score_threshold_of",
]
