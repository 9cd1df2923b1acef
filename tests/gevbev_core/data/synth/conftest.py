"""Shared synthetic scenario fixtures (built once per test session)."""

from __future__ import annotations

import pytest

from gevbev_core.data.synth import SynthScenario, make_scenario, render_frame
from gevbev_core.data.types import CavFrame


@pytest.fixture(scope="session")
def scenario() -> SynthScenario:
    return make_scenario(1234, frames=30, cavs=3, beams=64)


@pytest.fixture(scope="session")
def frame0(scenario: SynthScenario) -> tuple[CavFrame, ...]:
    return render_frame(scenario, 0)
