"""`gevbev demo` end to end through its command line: exit 0, the JSON a user scripts against."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from gevbev_ros.weights import DEFAULT_WEIGHTS


@pytest.mark.ros
@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="no shipped weights")
def test_demo_cli_prints_the_table_and_writes_the_json(
    ros_env: dict[str, str], tmp_path: Path
) -> None:
    out = tmp_path / "demo.json"
    done = subprocess.run(
        [sys.executable, "-m", "gevbev_ros.cli", "demo", "--json", str(out)],
        env=ros_env,
        capture_output=True,
        text=True,
        timeout=400,
        check=False,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "CPM bytes per frame on the wire" in done.stdout
    r = json.loads(out.read_text())
    assert r["frames"] == 8 and r["stale_shm_files"] == []
    for layer in ("road", "object"):
        assert set(r["bytes_per_frame"][layer]) == {"share_all", "cpm_all", "cpm_road"}
        assert r["iou_fused"][layer] is not None and r["iou_ego_only"][layer] is not None
    assert set(r["latency_ms"]) == {"p50", "p90", "max"}
    assert isinstance(r["drops"], int)
