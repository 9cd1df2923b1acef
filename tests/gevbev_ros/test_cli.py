"""`gevbev --help` lists every command without loading torch, rclpy or numpy (so it answers in
well under a second); `gevbev bench --runs N` runs bench_model with its own arguments."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from gevbev_ros.cli import COMMANDS

REPO = Path(__file__).resolve().parents[2]

PROBE = """
import contextlib, io, json, sys
from gevbev_ros.cli import main
out = io.StringIO()
with contextlib.redirect_stdout(out):
    try:
        main(["--help"])
    except SystemExit:
        pass
heavy = sorted(m for m in ("torch", "rclpy", "numpy", "rosbags") if m in sys.modules)
print(json.dumps([out.getvalue(), heavy]))
"""


def test_help_lists_every_command_without_heavy_imports() -> None:
    done = subprocess.run(
        [sys.executable, "-c", PROBE],
        check=False,
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    text, heavy = json.loads(done.stdout.strip().splitlines()[-1])
    assert heavy == []
    for name in COMMANDS:
        assert f"    {name}" in text


def test_bench_takes_its_own_arguments(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    args = ["bench", "--runs", "1", "--beams", "32", "--threads", "1", "--no-write"]
    done = subprocess.run(
        [sys.executable, "-m", "gevbev_ros.cli", *args, "--json", str(out)],
        check=False, capture_output=True, text=True, cwd=REPO, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(out.read_text())
    assert result["runs"] == 1 and result["beams"] == 32 and result["stages"]
