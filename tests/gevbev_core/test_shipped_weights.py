"""The shipped weights on a freshly generated test scene (a seed no training scene used).

The thresholds are the levels measured for the shipped checkpoint (docs/RESULTS.md) less a
margin for a 2-frame sample; the issue's targets are higher and are reported, not asserted.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from gevbev_core.data.synth import generate
from gevbev_core.eval.run import evaluate
from gevbev_core.model.checkpoint import load_checkpoint

WEIGHTS = Path(__file__).resolve().parents[2] / "gevbev_core" / "weights" / "gevbev.pt"
# Fused IoU_all (%) on this scene with the shipped weights (the campaign's: stage one
# fine-tuned on 168 streamed towns of both sensor models, stage two retrained on it): road
# 62.7, object 44.2; fused AP@0.7 stage one 10.7, stage two 62.4 (measured 2026-12-24; the
# previous weights: 61.7, 43.6, 7.7, 46.0). The floors are 90 % of the IoUs. The issue's
# targets (road 75, objects 60) are NOT reached: docs/RESULTS.md.
FLOORS = {"road": 56.4, "object": 39.8}


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    (scenario,) = generate(
        tmp_path_factory.mktemp("fresh"),
        scenarios=1,
        frames=2,
        cavs=3,
        seed=777_001,
        beams=64,
        lidar="carla",  # the default sensor model of OPV2V-format output
        split="test",
        points_format="bin",
        progress=False,
    )
    return scenario


def test_shipped_weights_load_and_reach_their_measured_level(scene: Path) -> None:
    assert WEIGHTS.is_file(), "gevbev_core/weights/gevbev.pt is missing (docs/RESULTS.md)"
    assert WEIGHTS.stat().st_size <= 10 * 2**20
    model, state = load_checkpoint(WEIGHTS)
    assert state["model_config"]["variant"] == "gevbev"
    result = evaluate(scene, model, progress=False)
    assert result["frames"] == 2
    for layer, floor in FLOORS.items():
        assert result[layer]["iou_all"] >= floor, (layer, result[layer])
    # The shipped stage two refines the fused boxes into better ones than its input.
    det = result["detection"]
    assert det["stage_two"]["ap70"] > det["stage_one"]["ap70"] + 5.0, det
