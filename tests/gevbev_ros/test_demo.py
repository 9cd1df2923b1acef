"""`gevbev demo` end to end through its command line on ONE core (taskset): what it prints."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from gevbev_ros.weights import DEFAULT_WEIGHTS


def _iou_rows(text: str) -> dict[str, list[float]]:
    """{layer: [ego only, share-all, CPM_all, CPM_road]} of the printed IoU table."""
    table = text.split("IoU_all (%) vs ground truth", 1)[1]
    rows = {}
    for layer in ("road", "object"):
        m = re.search(rf"^{layer}\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)$", table, re.M)
        assert m, f"no {layer} row in the IoU table:\n{table}"
        rows[layer] = [float(v) for v in m.groups()]
    return rows


@pytest.mark.ros
@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="no shipped weights")
@pytest.mark.skipif(shutil.which("taskset") is None, reason="no taskset")
def test_demo_on_one_core_fuses_every_frame_and_beats_the_ego_alone(
    ros_env: dict[str, str], tmp_path: Path
) -> None:
    out = tmp_path / "demo.json"
    done = subprocess.run(  # every process pinned to one core: the lock-step replay waits
        ["taskset", "-c", "0", sys.executable, "-m", "gevbev_ros.cli", "demo", "--json", str(out)],
        env=ros_env,
        capture_output=True,
        text=True,
        timeout=400,
        check=False,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    text = done.stdout
    assert "CPM bytes per frame on the wire" in text
    assert re.search(r"frames fused 8/8, responses 48, late 0, missing 0, dropped clouds 0;", text)
    assert "lockstep replay, 0 stalls" in text
    for layer, (ego, *fused) in _iou_rows(text).items():
        # cooperation pays: every mode's fused map beats the ego's own by >= 3 IoU points
        # (share-all / CPM_all / CPM_road on the sample bag: road +7 to +9, object +4 to +9)
        assert min(fused) >= ego + 3.0, (layer, text)
    r = json.loads(out.read_text())
    assert r["frames"] == 8 and r["stale_shm_files"] == []
    for layer, printed in _iou_rows(text).items():  # the JSON holds what was printed
        assert round(r["iou_ego_only"][layer], 1) == printed[0]
        assert round(r["iou_fused"][layer], 1) == printed[2]
        assert set(r["bytes_per_frame"][layer]) == {"share_all", "cpm_all", "cpm_road"}
    assert r["drops"] == 0 and r["fused_frames"] == 8
    # every frame scored with all its inputs (3 modes x 8 frames): no frame left out of a mean
    assert r["evaluations"] == r["evaluations_complete"] == 24, r
    assert "pooled over the frames as `gevbev eval` (24 of 24 evaluations complete)" in text
    # pooled over the frames (the table) and the mean of per-frame IoUs (beside it) differ,
    # but not by much on 8 frames of one town
    for layer in ("road", "object"):
        pooled, mean = r["iou_ego_only"][layer], r["iou_ego_only_frame_mean"][layer]
        assert pooled is not None and mean is not None and abs(pooled - mean) < 5.0, r
    # signed CPMs (enforce, the demo's default): nothing honest refused, the overhead shown
    sec = r["security"]
    assert sec["mode"] == "enforce" and sec["rejected"] == {} and sec["cpm_messages"] == 72
    assert 100 <= sec["signature_bytes_per_msg"] <= 230  # digest ~100 B, + 119 B certificate
    assert f"security enforce: SecurityBlock {sec['signature_bytes_per_msg']:,.0f} B" in text
