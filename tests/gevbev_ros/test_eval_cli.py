"""`gevbev eval --json` as a user runs it equals evaluate() in-process on the same split."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from gevbev_core.data.synth import generate
from gevbev_core.eval import evaluate
from gevbev_core.model.checkpoint import load_checkpoint
from gevbev_ros.weights import DEFAULT_WEIGHTS


@pytest.fixture(scope="module")
def tiny_split(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("eval_cli")
    generate(root, scenarios=2, frames=1, cavs=2, seed=4, beams=32, split="validate",
             points_format="bin", progress=False)  # fmt: skip
    return root / "validate"


def _without_seconds(r: dict) -> dict:
    return {k: v for k, v in r.items() if k != "seconds"}


def test_cli_json_equals_the_in_process_result(tiny_split: Path, tmp_path: Path):
    out = tmp_path / "eval.json"
    cmd = [sys.executable, "-m", "gevbev_ros.cli", "eval", "--data", str(tiny_split),
           "--json", str(out), "--bootstrap", "200", "--threads", "1"]  # fmt: skip
    run = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "split validate" in run.stdout and "OpenCOOD" in run.stdout
    # How the shipped model was trained (stage one's 2000 steps of 2 samples).
    assert (
        f"checkpoint {DEFAULT_WEIGHTS}: stage n/a, variant gevbev, step 2000, samples_seen 4000"
        in run.stdout
    )
    cli = json.loads(out.read_text())
    model, _ = load_checkpoint(DEFAULT_WEIGHTS)
    before = torch.get_num_threads()
    try:
        mine = evaluate(tiny_split, model, progress=False, threads=1, bootstrap=200)
    finally:
        torch.set_num_threads(before)
    assert cli["split"] == "validate" and cli["frames"] == 2
    # Through JSON as the CLI writes it (NaN -> null, tuples -> lists).
    assert _without_seconds(cli) == _without_seconds(json.loads(json.dumps(mine)))
