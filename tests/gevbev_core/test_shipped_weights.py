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
# Fused IoU_all (%) on this scene with the shipped weights (stage one at step 2000 + stage
# two): road 32.7, object 41.7; fused AP@0.7 stage one 1.8, stage two 17.8 (measured
# 2026-12-13). The floors are 80 % of the IoUs. The targets (road 80, objects 75)
# are NOT reached: docs/RESULTS.md.
FLOORS = {"road": 26.0, "object": 33.0}


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    (scenario,) = generate(
        tmp_path_factory.mktemp("fresh"),
        scenarios=1,
        frames=2,
        cavs=3,
        seed=777_001,
        beams=64,
        lidar="material",  # the shipped weights were trained on the material sensor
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
