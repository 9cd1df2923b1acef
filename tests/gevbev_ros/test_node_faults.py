"""A cav_node survives bad clouds and bad CPM requests, an ego_node bad stage-two keypoints:
logged, counted, good ones still served."""

from __future__ import annotations

import json
import signal
from pathlib import Path

import pytest
import torch

from gevbev_core.model.checkpoint import save_checkpoint
from gevbev_core.model.gevbev import GevBEV, ModelConfig
from gevbev_ros.topics import cav_remaps, ego_remaps, node_arguments, vehicle_namespace

DRIVER = str(Path(__file__).with_name("fault_driver.py"))
EGO_DRIVER = str(Path(__file__).with_name("ego_fault_driver.py"))
REPO = Path(__file__).resolve().parents[2]


def _final(out: str) -> dict:
    line = next(x for x in out.splitlines() if x.startswith("cav_node final: "))
    return json.loads(line.removeprefix("cav_node final: "))


@pytest.mark.ros
def test_cav_node_counts_bad_input_and_keeps_serving(spawn, tmp_path, checkpoint) -> None:
    args = node_arguments(
        namespace=vehicle_namespace("77"),
        remaps=cav_remaps("77"),
        params={"cav_id": "77", "checkpoint": checkpoint, "threads": 1, "grid_extent": 20.0},
    )
    node = spawn("-m", "gevbev_ros.nodes.cav_node", *args)
    driver = spawn(DRIVER, str(tmp_path / "got.json"), "77", "150")
    drv_out, _ = driver.communicate(timeout=200)
    assert driver.returncode == 0, drv_out
    node.send_signal(signal.SIGINT)
    out, _ = node.communicate(timeout=60)
    assert node.returncode == 0, out
    got = json.loads((tmp_path / "got.json").read_text())
    counters = _final(out)["counters"]
    assert counters["non_finite_points"] == 500  # the NaN cloud: dropped points, counted
    assert counters["empty_clouds"] == 2  # the NaN cloud and the empty cloud
    assert counters.get("failed_frames", 0) == 0
    assert counters["bad_cloud"] == 1  # the cloud without x, y, z
    assert counters["bad_request"] == 2  # invalid grid, mask claiming more cells
    assert counters["requests_not_for_me"] == 1
    assert got["responses"] == [4]  # only the valid request was answered
    assert got["maps"] == [1_700_000_000_000_000_000 + k * 100_000_000 for k in (0, 1, 3)]
    assert "lacks fields" in out and "CpmRequest from 'ego'" in out  # logged with the reason
    # The viewer's confidence grid shows the map's observed road cells (percent), -1 elsewhere.
    cells, shown = got["good_map_road_cells"], got["good_viewer"]
    assert cells and shown is not None
    assert shown["observed"] == cells
    assert -1 in shown["values"]  # the grid's corners lie beyond the ring cloud
    assert all(v == -1 or 0 <= v <= 100 for v in shown["values"])


@pytest.fixture(scope="module")
def stage_two_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from gevbev_core.model.heads.roi import RoiHeadConfig

    torch.manual_seed(0)
    model = GevBEV(ModelConfig(roi_head=RoiHeadConfig()))
    path = tmp_path_factory.mktemp("ckpt2") / "random_stage_two.pt"
    save_checkpoint(path, {"model_config": model.config.to_dict(), "model": model.state_dict()})
    return path


@pytest.mark.ros
def test_ego_node_counts_bad_keypoints_and_refines_with_good_ones(
    spawn, tmp_path, stage_two_checkpoint
) -> None:
    args = node_arguments(
        namespace=vehicle_namespace("77"),
        remaps=ego_remaps("77", ["88"], ["cpm_all"]),
        params={
            "ego_id": "77", "cavs": ["88"], "modes": ["cpm_all"], "deadline_ms": 5000.0,
            "grid_extent": 20.0, "checkpoint": stage_two_checkpoint,
        },
    )  # fmt: skip
    node = spawn("-m", "gevbev_ros.nodes.ego_node", *args)
    driver = spawn(EGO_DRIVER, str(tmp_path / "got.json"), "77", "88", "150")
    drv_out, _ = driver.communicate(timeout=200)
    assert driver.returncode == 0, drv_out
    node.send_signal(signal.SIGINT)
    out, _ = node.communicate(timeout=60)
    assert node.returncode == 0, out
    got = json.loads((tmp_path / "got.json").read_text())
    assert got["stage_two"] == [True, True, True]  # the primary mode asks for keypoints
    bad_pose, first, second = got["stats"]
    # Frame 0: a response whose pose is not rigid is rejected (counted invalid), not fused,
    # and the node goes on. Frame 1: the cooperative keypoints are corrupt - logged, counted,
    # the ego's own used; its evidence was still fused. Frame 2: both CAVs' keypoints reach
    # the refinement.
    assert bad_pose["senders"] == [] and bad_pose["invalid"] == 1
    assert bad_pose["keypoints_used"] == 200
    assert first["senders"] == ["88"] and second["senders"] == ["88"]
    assert first["keypoints_used"] == 200 and second["keypoints_used"] == 400
    assert second["boxes_refined"] >= 1
    # the stats count what came: the 500 corrupt bytes, then the real payload
    assert first["stage_two_bytes"][0] > 500 and second["stage_two_bytes"][0] > 2000
    assert "share of '88': keypoints" in out and "'bad_keypoints': 1" in out
    assert "rigid 4x4" in out  # the reason is logged
