"""A one-frame, two-CAV synthetic training scene shared by the training tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from gevbev_core.data.synth import generate


@pytest.fixture(scope="package")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    (scenario,) = generate(
        tmp_path_factory.mktemp("train"),
        scenarios=1,
        frames=1,
        cavs=2,
        seed=4711,
        beams=32,
        split="train",
        points_format="bin",
        progress=False,
    )
    return scenario
