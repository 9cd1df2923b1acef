"""campaign/gpu_slice.sh, the prepared GPU slice, run here on the CPU: it trains, writes its
checkpoint and log into OUT, and a second run resumes the first's checkpoint."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[2] / "campaign" / "gpu_slice.sh"


def _slice(out: Path) -> str:
    # MINUTES=0.01: the wall-clock stop ends the run after its first step
    env = {**os.environ, "DEVICE": "cpu", "PYTHON": sys.executable, "MINUTES": "0.01"}
    env.update(WORKERS="1", OUT=str(out))
    done = subprocess.run(
        ["bash", str(SCRIPT)], check=False, env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout


@pytest.mark.slow
def test_gpu_slice_trains_on_the_cpu_and_resumes(tmp_path: Path) -> None:
    first = _slice(tmp_path)
    state = torch.load(tmp_path / "gpu_stage_one.pt", map_location="cpu", weights_only=False)
    assert state["step"] == 1 and state["samples_seen"] == 8
    assert "gpu_slice: step 1, 8 samples" in first
    second = _slice(tmp_path)
    assert "resuming" in second and "gpu_slice: step 2, 16 samples" in second
    log = (tmp_path / "gpu_slice.log").read_text()
    assert log.count("gpu_slice: start") == 2
