"""`gevbev demo` end to end: separate processes over DDS, exact bytes, clean shutdown."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from rosbags.rosbag2 import Reader

from gevbev_ros.bridge.wire import pad_cdr

SAMPLE = Path(__file__).resolve().parents[2] / "bags" / "sample"


@pytest.mark.ros
def test_demo_measures_exactly_the_recorded_bytes(ros_env: dict[str, str], tmp_path: Path) -> None:
    out = tmp_path / "demo.json"
    done = subprocess.run(
        [sys.executable, "-m", "gevbev_ros.cli", "demo", "--rate", "2", "--json", str(out)],
        env=ros_env,
        capture_output=True,
        text=True,
        timeout=240,
        check=False,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "bytes on the wire per frame" in done.stdout
    result = json.loads(out.read_text())
    assert result["stale_shm_files"] == []
    assert set(result["exit_codes"].values()) == {0}
    recorded: dict[str, int] = {}
    with Reader(SAMPLE) as reader:
        for conn, _, raw in reader.messages():
            if conn.topic.startswith(("/cav_", "/gt/")):
                recorded[conn.topic] = recorded.get(conn.topic, 0) + len(pad_cdr(raw))
    measured = {row["topic"]: row["bytes_total"] for row in result["topics"]}
    assert measured == recorded
