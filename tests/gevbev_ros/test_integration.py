"""The whole suite on the sample bag: separate processes over DDS, shipped weights."""

from __future__ import annotations

from collections import Counter

import pytest

from gevbev_ros.demo import SAMPLE_BAG, DemoConfig, bag_topics, run_demo
from gevbev_ros.weights import DEFAULT_WEIGHTS

pytestmark = [
    pytest.mark.ros,
    pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="no shipped weights"),
]


def _metered(result: dict) -> Counter:
    return Counter((sender, nbytes) for sender, _, nbytes, _ in result["metered_responses"])


def _published(result: dict) -> Counter:
    return Counter(
        (cav, nbytes)
        for cav, rows in result["published_responses"].items()
        for _, _, nbytes in rows
    )


def test_demo_pipeline_fuses_and_meters_exact_bytes(ros_env, monkeypatch) -> None:
    for key, value in ros_env.items():
        monkeypatch.setenv(key, value)
    r = run_demo(DemoConfig(domain_id=int(ros_env["ROS_DOMAIN_ID"])))  # lock-step replay
    assert set(r["exit_codes"].values()) == {0} and r["stale_shm_files"] == []
    # paced by the nodes: every cloud processed, every frame fused with both CAVs' answers
    assert r["drops"] == 0 and r["lockstep_stalls"] == 0
    assert r["fused_frames"] == r["frames"] == 8 and r["missing"] == 0
    assert r["responses"] == 2 * 3 * r["frames"]  # two CAVs answer three modes a frame
    # every published response was metered with exactly the bytes the node published
    assert _metered(r) == _published(r)
    for layer in ("road", "object"):
        assert r["iou_fused"][layer] >= r["iou_ego_only"][layer]
        b = r["bytes_per_frame"][layer]
        assert 0 < b["cpm_road"] <= b["cpm_all"] <= b["share_all"]
    # stage two: the primary mode's responses carry keypoints (the meter counts them) and the
    # ego refines its late-fused boxes with them and with its own
    s2 = r["stage_two"]
    assert s2["bytes_per_frame"] > 10_000
    # one CAV shares at most 4096 keypoints: more means the cooperative CAVs' arrived too
    assert s2["keypoints_per_frame"] > 4096
    assert s2["boxes_refined_per_frame"] > 0


def test_killed_cav_node_is_reported_missing_and_the_rest_goes_on(ros_env, monkeypatch) -> None:
    for key, value in ros_env.items():
        monkeypatch.setenv(key, value)
    cavs = sorted(t.split("/")[1][4:] for t in bag_topics(SAMPLE_BAG) if t.endswith("/points"))
    victim = cavs[-1]
    r = run_demo(DemoConfig(domain_id=int(ros_env["ROS_DOMAIN_ID"]), kill=(victim, 2.5)))
    assert r["killed"] == victim
    assert r["missing"] > 0  # the ego reported the dead CAV in its stats
    survivors = {s for s, _, _, _ in r["metered_responses"]}
    assert victim not in r["published_responses"] and cavs[1] in survivors
    assert r["fused_frames"] == r["frames"]  # the ego went on, each frame without the victim
    assert all(code == 0 for name, code in r["exit_codes"].items() if name != f"cav_{victim}")
