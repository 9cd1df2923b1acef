"""Floods and bounds: the demo's nodes (enforce) under a >= 1 kHz flood of CPM requests from
several processes (unsigned, forged-signature, garbage), oversize requests and 1 MiB forged
responses: every frame is still fused from the real CAV, every refused message is counted
by reason, and each node's peak memory stays within its bound."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gevbev_core.trust import init_ca, issue
from gevbev_ros.demo import SAMPLE_BAG, DemoConfig, bag_cavs, run_demo
from gevbev_ros.weights import DEFAULT_WEIGHTS

FLOODER = Path(__file__).with_name("flooder.py")
EGO, VICTIM = bag_cavs(SAMPLE_BAG)[:2]  # the sample bag's ego and one cooperative CAV
#: (kind, Hz): three request floods of 400 Hz each, plus the large messages, for FLOOD_S
FLOODS = (("unsigned", 400), ("forged", 400), ("garbage", 400), ("oversize", 5), ("response", 20))
FLOOD_S = 45.0
#: Peak RSS bounds (MiB, VmHWM) measured without a flood plus the message queues: a cav_node
#: holds the model and at most QUEUE_DEPTH (10) requests of <= 1 MiB; the ego_node at most
#: 10 responses of <= 16 MiB per cooperative CAV.
RSS_BOUND_MB = {"cav_node": 1500.0, "ego_node": 1200.0}


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="no shipped weights")
# One rerun: how many real requests survive the flood depends on the 2 cores' scheduling
# (20-23 of 24 measured; 16 in 1 of 4 full suites on 2026-12-22 with a training beside it).
@pytest.mark.flaky(reruns=1, reruns_delay=5)
def test_flood_keeps_real_frames_and_memory_bounded(ros_env: dict[str, str], tmp_path: Path):
    store = tmp_path / "keys"
    init_ca(store)
    issue(store, "666")
    reports = {kind: tmp_path / f"{kind}.json" for kind, _ in FLOODS}
    config = DemoConfig(
        cavs=(EGO, VICTIM),
        keys_dir=store,
        domain_id=int(ros_env["ROS_DOMAIN_ID"]),
        json_out=tmp_path / "demo.json",
        companions=tuple(
            (
                f"flood_{kind}",
                (str(FLOODER), kind, str(hz), str(FLOOD_S), str(reports[kind]), EGO, VICTIM),
            )
            for kind, hz in FLOODS
        ),
    )
    r = run_demo(config)
    sent = {kind: json.loads(path.read_text()) for kind, path in reports.items()}
    requests = [sent[k] for k in ("unsigned", "forged", "garbage")]
    rate = sum(s["sent"] for s in requests) / max(s["seconds"] for s in requests)
    print(json.dumps({"sent": sent, "rate_hz": rate, "security": r["security"],
                      "peak_rss_mb": r["peak_rss_mb"], "latency_ms": r["latency_ms"],
                      "counters": r["node_counters"], "ego": r["ego_counters"]}))  # fmt: skip
    assert rate >= 1000.0, sent
    # real frames fused while the flood lasted (lock-step: the next frame after the last)
    start, end = min(s["start"] for s in requests), max(s["end"] for s in requests)
    during = [s for s in r["fusion_stats"] if start <= s["received_s"] <= end]
    assert len(during) >= 2, (len(during), r["fusion_stats"])
    # the real CAV's answers still fused: all 8 frames fused, and (on this shared 2-core
    # machine, measured 20 of 24, 2 late and 2 lost in the queue) most requests
    assert r["fused_frames"] == r["frames"] == 8
    real = [s for s in r["fusion_stats"] if s["senders"] == [VICTIM]]
    assert len(real) >= 0.75 * len(r["fusion_stats"]), r["fusion_stats"]
    # what the nodes refused, counted by reason: each cav_node saw the request floods
    for cav in (EGO, VICTIM):
        c = r["node_counters"][cav]
        kinds = ("unsigned", "stale", "bad_signature", "undecodable", "oversize")
        refused = sum(c.get(f"rejected_{k}", 0) for k in kinds)
        assert refused >= 0.8 * sum(s["sent"] for s in requests), (cav, c)
        assert c.get("rejected_oversize", 0) >= 1
    assert r["ego_counters"].get("rejected_unsigned", 0) >= 0.8 * sent["response"]["sent"]
    for name, peak in r["peak_rss_mb"].items():
        kind = "ego_node" if name == "ego_node" else "cav_node" if name.startswith("cav_") else ""
        if kind:
            assert peak <= RSS_BOUND_MB[kind], (name, peak)
