"""Stage-two training through its real paths: `gevbev train --stage two` (a subprocess, as a
user runs it) trains the RoI head on the frozen stage one of a checkpoint, and the whole model
it writes loads, its stage one bit for bit the checkpoint's."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch

from gevbev_core.model.checkpoint import checkpoint_summary, load_checkpoint, save_checkpoint
from gevbev_core.model.gevbev import GevBEV
from tests.gevbev_core.train.tiny import tiny_model


def test_gevbev_train_stage_two(scene: Path, tmp_path: Path) -> None:
    torch.manual_seed(5)
    stage_one = GevBEV(tiny_model())
    init = tmp_path / "one.pt"
    save_checkpoint(
        init,
        {"model_config": stage_one.config.to_dict(), "model": stage_one.state_dict(), "step": 7},
    )
    out = tmp_path / "two.pt"
    cmd = [
        sys.executable, "-m", "gevbev_ros.cli", "train", "--stage", "two", "--init", str(init),
        "--data", str(scene), "--out", str(out), "--steps", "2", "--batch-size", "2",
        "--threads", "1", "--log-every", "1",
    ]  # fmt: skip
    done = subprocess.run(
        cmd,
        capture_output=True,
        text=True,
        check=False,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert done.returncode == 0, done.stderr
    assert "stage two: caching stage one on 1 frames" in done.stdout
    assert "step 2/2" in done.stdout and "done: step 2/2" in done.stdout
    model, state = load_checkpoint(out)
    assert model.roi_head is not None and state["stage"] == "two"
    assert state["stage_two"]["samples"] == 2  # one frame, two CAVs as the ego
    assert state["towns_seen"] == 1
    summary = checkpoint_summary(state)
    assert summary["stage"] == "two" and summary["step"] == 2 and summary["init"]["step"] == 7
    before, after = stage_one.state_dict(), model.state_dict()
    for key, value in before.items():  # the frozen stage one: unchanged, BN statistics too
        assert torch.equal(after[key], value), key
    trained = [k for k in after if k.startswith("roi_head.") and k.endswith("weight")]
    assert trained


def test_stage_two_refuses_a_stream(tmp_path: Path) -> None:
    cmd = [
        sys.executable, "-m", "gevbev_ros.cli", "train", "--stage", "two", "--init", "x.pt",
        "--stream", "carla", "--out", str(tmp_path / "o.pt"),
    ]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert done.returncode == 2 and "not --stream" in done.stderr
