"""`gevbev demo`: the main job as separate OS processes over DDS on loopback, then the byte table.

Today's slice: bag_play replays the sample bag (OPV2V-format synthetic scene -> MCAP) and the
cpm_meter measures the exact bytes of every message on the topics. The perception nodes join
this orchestration as they land (cav_node per CAV, ego fusion node).
"""

from __future__ import annotations

import json
import random
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gevbev_ros.procs import ProcessGroup
from gevbev_ros.rosenv import REPO_ROOT, ros_environment

SAMPLE_BAG = REPO_ROOT / "bags" / "sample"


class DemoError(RuntimeError):
    """The demo could not run (missing bag, a process failed or timed out)."""


@dataclass(frozen=True)
class DemoConfig:
    bag: Path = SAMPLE_BAG
    rate: float = 1.0
    json_out: Path | None = None
    domain_id: int | None = None
    timeout_s: float = 300.0
    echo: bool = False


def bag_topics(bag: Path) -> dict[str, str]:
    """{topic: msgtype} of a rosbag2 directory."""
    from rosbags.rosbag2 import Reader

    with Reader(bag) as reader:
        return {c.topic: c.msgtype for c in reader.connections}


def run_demo(config: DemoConfig) -> dict[str, Any]:
    """Run the processes, return the meter summary; raise DemoError on any failure."""
    if not (config.bag / "metadata.yaml").is_file():
        raise DemoError(
            f"{config.bag}: no rosbag2 directory there; regenerate it with bags/make_sample.sh"
        )
    topics = bag_topics(config.bag)
    clouds = sorted(t for t, ty in topics.items() if ty == "sensor_msgs/msg/PointCloud2")
    domain = config.domain_id if config.domain_id is not None else random.randint(1, 100)
    env = ros_environment(domain_id=domain)
    env["PYTHONUNBUFFERED"] = "1"
    group = ProcessGroup(env, echo=config.echo)
    with tempfile.TemporaryDirectory(prefix="gevbev-demo-") as tmp:
        meter_json = Path(tmp) / "meter.json"
        try:
            meter = group.start(
                "cpm_meter",
                [
                    "-m",
                    "gevbev_ros.nodes.cpm_meter",
                    "--topics",
                    "/cav_*",
                    "/gt/*",
                    "--json",
                    str(meter_json),
                    "--summary-period",
                    "5",
                ],
            )
            if not meter.wait_for_line("cpm_meter: ready", 30):
                raise DemoError("cpm_meter did not start:\n" + "\n".join(meter.lines))
            player = group.start(
                "bag_play",
                [
                    "-m",
                    "gevbev_ros.nodes.bag_play",
                    str(config.bag),
                    "--rate",
                    str(config.rate),
                    "--wait-subscribers",
                    "20",
                    "--wait-topics",
                    *clouds,
                ],
            )
            started = time.monotonic()
            while player.proc.poll() is None:
                if time.monotonic() - started > config.timeout_s:
                    raise DemoError(f"bag_play did not finish within {config.timeout_s:.0f} s")
                time.sleep(0.1)
            if player.proc.returncode != 0:
                raise DemoError("bag_play failed:\n" + "\n".join(player.lines))
            time.sleep(1.0)  # the last messages reach the meter
        finally:
            codes = group.stop_all()
        bad = {name: code for name, code in codes.items() if code != 0}
        if bad:
            raise DemoError(f"processes exited with errors: {bad}")
        summary = json.loads(meter_json.read_text())["summary"]
    stale = group.stale_shm()
    result = {
        "bag": str(config.bag),
        "domain_id": domain,
        "topics": summary,
        "exit_codes": codes,
        "stale_shm_files": stale,
    }
    if config.json_out is not None:
        config.json_out.write_text(json.dumps(result, indent=1))
    return result


def print_table(result: dict[str, Any]) -> None:
    rows = result["topics"]
    frames = max((r["frames"] for r in rows), default=0)
    print(f"\nbytes on the wire per frame ({frames} frames replayed from {result['bag']}):")
    print(f"{'topic':<34} {'type':<34} {'msgs':>5} {'bytes/frame':>12}")
    for r in rows:
        print(
            f"{r['topic']:<34} {r['msgtype']:<34} {r['messages']:>5} "
            f"{r['bytes_per_frame']:>12,.0f}"
        )
    total = sum(r["bytes_per_frame"] for r in rows if r["frames"] > 1)
    print(f"{'all per-frame topics':<34} {'':<34} {'':>5} {total:>12,.0f}")
    print(
        f"processes: {result['exit_codes']} (0 = clean exit); stale shm files: "
        f"{len(result['stale_shm_files'])}"
    )
