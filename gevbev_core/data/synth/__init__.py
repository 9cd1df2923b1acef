"""Procedural synthetic world (town, traffic, LiDAR) that writes OPV2V-format scenarios."""

from gevbev_core.data.synth.generate import (
    BEV_GRID,
    FRAME_STEP,
    LIDAR_HEIGHT,
    SEED_BLOCK,
    SPLITS,
    SynthScenario,
    generate,
    hd_map,
    make_scenario,
    render_frame,
    scenario_names,
    scenario_seed,
)
from gevbev_core.data.synth.lidar import LidarSpec, RayHits, Scan, raycast, to_points
from gevbev_core.data.synth.town import Town, make_town
from gevbev_core.data.synth.traffic import Traffic, simulate

__all__ = [
    "BEV_GRID",
    "FRAME_STEP",
    "LIDAR_HEIGHT",
    "SEED_BLOCK",
    "SPLITS",
    "LidarSpec",
    "RayHits",
    "Scan",
    "SynthScenario",
    "Town",
    "Traffic",
    "generate",
    "hd_map",
    "make_scenario",
    "make_town",
    "raycast",
    "render_frame",
    "scenario_names",
    "scenario_seed",
    "simulate",
    "to_points",
]
