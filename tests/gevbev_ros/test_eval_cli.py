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
from gevbev_core.model.checkpoint import checkpoint_summary, load_checkpoint, read_checkpoint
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
    # How the shipped model was trained: its record, and the chain of runs it was built on.
    rec = checkpoint_summary(read_checkpoint(DEFAULT_WEIGHTS))
    assert rec["stage"] == "two" and rec["towns_seen"] and rec["init"]["stage"] == "one"
    assert (
        f"checkpoint {DEFAULT_WEIGHTS}: stage two, variant gevbev, step {rec['step']}, "
        f"samples_seen {rec['samples_seen']}, towns_seen {rec['towns_seen']}, "
        f"cpu_hours {rec['cpu_hours']}; built on (stage one, variant gevbev, "
        f"step {rec['init']['step']}, samples_seen {rec['init']['samples_seen']}, "
        f"towns_seen {rec['init']['towns_seen']}, cpu_hours {rec['init']['cpu_hours']}; "
        "built on (stage n/a, variant gevbev, step 2000, samples_seen 4000" in run.stdout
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
