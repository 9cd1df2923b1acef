"""The threat and the defence over real DDS: a spoofer answering first under a cooperative
CAV's id and a replayer re-sending its captured responses, against the demo's nodes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gevbev_core.trust import init_ca, issue
from gevbev_ros.demo import SAMPLE_BAG, DemoConfig, bag_cavs, run_demo
from gevbev_ros.weights import DEFAULT_WEIGHTS

ATTACKER = Path(__file__).with_name("attacker.py")
EGO, VICTIM = bag_cavs(SAMPLE_BAG)[:2]  # the sample bag's ego and its one cooperative CAV


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="no shipped weights")
@pytest.mark.parametrize("security", ["enforce", "off"])
# One rerun: on an idle machine the first frames' FusionStats went out before the cpm_meter's
# reader had matched the ego's writer (18 of 24 recorded in 1 of 5 full suites on 2026-12-22).
# The demo now waits until the meter's reader matched each writer ("cpm_meter: matched");
# the writer's own match of that reader can still trail it by a discovery message, which is
# not observable from outside: the rerun stays for that.
@pytest.mark.flaky(reruns=1, reruns_delay=5)
def test_spoofed_and_replayed_responses(
    security: str, ros_env: dict[str, str], tmp_path: Path
) -> None:
    store = tmp_path / "keys"
    init_ca(store)
    issue(store, "666")  # the spoofer holds a valid fleet certificate of its own
    reports = {kind: tmp_path / f"{kind}.json" for kind in ("spoof", "replay")}
    config = DemoConfig(
        cavs=(EGO, VICTIM),
        security=security,
        keys_dir=store,
        domain_id=int(ros_env["ROS_DOMAIN_ID"]),
        companions=tuple(
            (f"{kind}er", (str(ATTACKER), kind, VICTIM, str(path)))
            for kind, path in reports.items()
        ),
    )
    r = run_demo(config)
    spoofs, replays = (json.loads(p.read_text()) for p in reports.values())
    requests = 3 * r["frames"]  # one per mode and frame
    assert len(spoofs) == requests  # the spoofer answered every request
    assert len(replays) >= requests  # every real response replayed (and the spoofs too)
    stats = r["fusion_stats"]
    assert len(stats) == requests
    forged = {(seq, size) for seq, size, _ in spoofs}
    fused_spoofs = [
        s["request_seq"]
        for s in stats
        for sender, size in zip(s["senders"], s["response_bytes"], strict=True)
        if sender == VICTIM and (s["request_seq"], size) in forged
    ]
    rejected = r["security"]["rejected"]
    if security == "enforce":
        assert fused_spoofs == []
        # every request of every frame fused with the real CAV's answer
        assert all(s["senders"] == [VICTIM] for s in stats), stats
        assert r["fused_frames"] == r["frames"] == 8
        # every forged and every replayed message refused, by reason: a spoof that comes after
        # the real answer is a replay of its key; one that names its certificate by digest
        # only, after its certificate was refused so, is unknown
        kinds = {"replay", "sender_mismatch", "unknown_certificate"}
        assert set(rejected) <= kinds and rejected["replay"] >= requests, rejected
        assert sum(rejected.values()) == len(spoofs) + len(replays), rejected
        mismatch = rejected.get("sender_mismatch", 0)
        assert r["ego_counters"].get("rejected_sender_mismatch", 0) == mismatch
    else:
        # the threat is real: without signatures the forged evidence is fused
        assert len(fused_spoofs) >= r["frames"], (fused_spoofs, stats)
        assert rejected == {}
