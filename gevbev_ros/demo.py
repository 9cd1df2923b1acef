"""`gevbev demo`: the main job as separate OS processes over DDS on loopback, then the table.

bag_play replays a bag (OPV2V-format scenes as MCAP), one cav_node per CAV turns its clouds into
evidential maps and answers CPM requests, the ego_node requests (CPM_all, CPM_road, share-all),
fuses and reports, the gt_monitor scores the fused maps against the bag's ground truth and the
cpm_meter measures the exact bytes of every CPM on the topics. The nodes' private topics are
remapped to the shared names (gevbev_ros.topics). All run on their own DDS domain over
loopback and are stopped cleanly at the end.
"""

from __future__ import annotations

import json
import math
import re
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypedDict

import numpy as np

from gevbev_ros.meter import SECURITY, STAGE_TWO
from gevbev_ros.procs import Child, ProcessGroup
from gevbev_ros.rosenv import random_domain_id, ros_environment, sample_bag
from gevbev_ros.topics import (
    cav_remaps,
    ego_remaps,
    monitor_remaps,
    node_arguments,
    vehicle_namespace,
)

SAMPLE_BAG = sample_bag()  # by the ament index, as a workspace install has it
LAYERS = ("road", "object")
MODES = ("share_all", "cpm_all", "cpm_road")


class Where(TypedDict, total=False):
    """Where a child runs: ProcessGroup.start's prefix (e.g. `ip netns exec NS`) and env."""

    prefix: list[str]
    env: dict[str, str]


class DemoError(RuntimeError):
    """The demo could not run (missing bag or weights, a process failed or timed out)."""


@dataclass(frozen=True)
class DemoConfig:
    bag: Path = SAMPLE_BAG
    rate: float | None = None  # None: lock-step replay paced by the nodes; else timed at rate
    checkpoint: Path | None = None
    cavs: tuple[str, ...] | None = None  # None: every CAV of the bag; the first is the ego
    json_out: Path | None = None
    domain_id: int | None = None
    deadline_ms: float = 5000.0
    u_ego: float = 0.5
    timeout_s: float = 480.0
    echo: bool = False
    kill: tuple[str, float] | None = None  # fault injection: SIGKILL cav_node ID after S s
    security: str = "enforce"  # the nodes' parameter security: off | sign | enforce
    keys_dir: Path | None = None  # key store (vehicles missing there are issued); None: a new one
    # further processes on the demo's domain (name, python arguments), e.g. a test's attacker;
    # each gets GEVBEV_KEYS_DIR in its environment
    companions: tuple[tuple[str, tuple[str, ...]], ...] = ()


def bag_topics(bag: Path) -> dict[str, str]:
    """{topic: msgtype} of a rosbag2 directory."""
    from rosbags.rosbag2 import Reader

    with Reader(bag) as reader:
        return {c.topic: c.msgtype for c in reader.connections}


def bag_cavs(bag: Path) -> list[str]:
    """The CAV ids of a bag (those with a /cav_<id>/lidar/points topic), sorted: the first is
    the ego."""
    return sorted(
        m.group(1) for t in bag_topics(bag) if (m := re.fullmatch(r"/cav_(.+)/lidar/points", t))
    )


def bag_frames(bag: Path, topic: str) -> int:
    from rosbags.rosbag2 import Reader

    with Reader(bag) as reader:
        return sum(c.msgcount for c in reader.connections if c.topic == topic)


def run_demo(config: DemoConfig) -> dict[str, Any]:
    """Run the processes; return the results (raises DemoError on any failure)."""
    ckpt, cavs, frames = demo_inputs(config)
    ego = cavs[0]
    domain = config.domain_id if config.domain_id is not None else random_domain_id()
    env = ros_environment(domain_id=domain)
    env["PYTHONUNBUFFERED"] = "1"
    group = ProcessGroup(env, echo=config.echo)
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="gevbev-demo-") as tmp:
        meter_json = Path(tmp) / "meter.json"
        keys = demo_keys(config.keys_dir or Path(tmp) / "keys", cavs)
        env["GEVBEV_KEYS_DIR"] = str(keys)
        try:
            meter = group.start(
                "cpm_meter",
                [
                    "-m",
                    "gevbev_ros.nodes.cpm_meter",
                    "--json",
                    str(meter_json),
                    "--summary-period",
                    "1",
                ],
            )
            # the ego refines with the RoI head of the model the CAVs run
            ego_node = start_ego_node(
                group,
                ego,
                cavs[1:],
                deadline_ms=config.deadline_ms,
                u_ego=config.u_ego,
                checkpoint=ckpt,
                security=config.security,
                keys_dir=str(keys),
            )
            monitor = start_gt_monitor(group, ego)
            nodes = [
                start_cav_node(group, c, ckpt, security=config.security, keys_dir=str(keys))
                for c in cavs
            ]
            extra = [group.start(name, list(args)) for name, args in config.companions]
            wait_ready([meter, ego_node, monitor, *nodes, *extra])
            metered = ["/cpm/request", "/ego/stats", "/ego/evaluation"]
            wait_metering(meter, metered + [f"/cav_{c}/cpm/response" for c in cavs])
            # every topic a node reads from the bag has its subscriber before frame 1: a
            # volatile message published before the match is lost (the first frames' GT
            # objects went missing that way and with them those frames' object IoU)
            inputs = [f"/cav_{c}/{t}" for c in cavs for t in ("lidar/points", "pose")]
            inputs.append("/gt/objects")
            player = group.start(
                "bag_play",
                [
                    "-m",
                    "gevbev_ros.nodes.bag_play",
                    str(config.bag),
                    *pacing(config, cavs),
                    "--wait-subscribers",
                    "30",
                    "--wait-topics",
                    *inputs,
                    "--quiet",
                ],
            )
            play_started = time.monotonic()
            killed = None
            while player.proc.poll() is None:
                if config.kill and killed is None:
                    victim, after = config.kill
                    if time.monotonic() - play_started >= after:
                        killed = next(n for n in nodes if n.name == f"cav_{victim}")
                        killed.proc.kill()
                if time.monotonic() - started > config.timeout_s:
                    raise DemoError(f"bag_play did not finish within {config.timeout_s:.0f} s")
                time.sleep(0.2)
            if player.proc.returncode != 0:
                raise DemoError("bag_play failed:\n" + "\n".join(player.lines))
            _wait_idle(meter, config, started)
            peak_rss = group.peak_rss_mb()
        finally:
            codes = group.stop_all()
        bad = {
            name: code
            for name, code in codes.items()
            if code != 0 and not (config.kill and name == f"cav_{config.kill[0]}")
        }
        if bad:
            by_name = {c.name: c for c in group.children}
            tails = "\n".join(
                f"--- {name} (exit {code}), last lines:\n"
                + "\n".join(list(by_name[name].lines)[-25:])
                for name, code in bad.items()
                if name in by_name
            )
            raise DemoError(f"processes exited with errors: {bad}\n{tails}")
        meter_data = json.loads(meter_json.read_text())
    finals = [node_final(n.lines) for n in nodes]
    finals = [f for f in finals if f]  # a killed node leaves none
    ego_final = node_final(ego_node.lines, "ego_node")
    scores = node_final(monitor.lines, "gt_monitor")
    result = summarize(meter_data["messages"], finals, frames=frames, cavs=cavs, scores=scores)
    result["security"] = security_summary(
        config.security, meter_data["messages"], [ego_final, *finals]
    )
    result["ego_counters"] = ego_final.get("counters", {})
    result.update(
        {
            "bag": str(config.bag),
            "checkpoint": str(ckpt),
            "domain_id": domain,
            "pacing": "lockstep" if config.rate is None else f"timed x{config.rate}",
            "lockstep_stalls": _stalls(player.lines),
            "deadline_ms": config.deadline_ms,
            "exit_codes": codes,
            "stale_shm_files": group.stale_shm(),
            "peak_rss_mb": peak_rss,
            "killed": config.kill[0] if config.kill else None,
            "published_responses": {f["cav_id"]: f["published_responses"] for f in finals},
            "fusion_stats": [
                {"mode": m["mode"], "received_s": m.get("received_s", 0.0), **m["extra"]}
                for m in meter_data["messages"]
                if m["msgtype"].endswith("/FusionStats")
            ],
            "metered_responses": [
                [m["sender"], m["topic"], m["bytes"], _seq_of(m)]
                for m in meter_data["messages"]
                if m["msgtype"].endswith("/CpmResponse")
            ],
            "seconds": round(time.monotonic() - started, 1),
        }
    )
    if config.json_out is not None:
        config.json_out.write_text(json.dumps(result, indent=1))
    return result


def demo_inputs(config: DemoConfig) -> tuple[Path, list[str], int]:
    """(checkpoint, CAVs with the ego first, frames) of a demo; DemoError when the bag, the
    checkpoint or the CAVs are not there."""
    from gevbev_ros.weights import DEFAULT_WEIGHTS

    if not (config.bag / "metadata.yaml").is_file():
        raise DemoError(f"{config.bag}: no rosbag2 directory; regenerate: bags/make_sample.sh")
    ckpt = config.checkpoint or DEFAULT_WEIGHTS
    if not ckpt.is_file():
        raise DemoError(f"{ckpt}: no model checkpoint (train one: gevbev train, or --checkpoint)")
    in_bag = bag_cavs(config.bag)
    cavs = list(config.cavs) if config.cavs else in_bag
    missing = [c for c in cavs if c not in in_bag]
    if missing or len(cavs) < 2:
        raise DemoError(f"CAVs {cavs}: need >= 2 of the bag's CAVs {in_bag}")
    return ckpt, cavs, bag_frames(config.bag, f"/cav_{cavs[0]}/lidar/points")


def pacing(config: DemoConfig, cavs: list[str]) -> list[str]:
    """bag_play's pacing arguments: lock-step on every live CAV's map and the ego's stats of
    every mode, or the recorded timing scaled by config.rate."""
    if config.rate is not None:
        return ["--rate", str(config.rate)]
    victim = config.kill[0] if config.kill else None
    maps = [f"{vehicle_namespace(c)}/evidential_map" for c in cavs if c != victim]
    timeout = config.deadline_ms / 1000.0 + 120.0
    return ["--lockstep", *maps, f"/ego/stats={len(MODES)}", "--lockstep-timeout", str(timeout)]


def _stalls(lines: Any) -> int:
    for line in reversed(list(lines)):
        if m := re.search(r"(\d+) lockstep stalls", line):
            return int(m.group(1))
    return 0


def demo_keys(directory: Path, cavs: list[str]) -> Path:
    """A key store with a certificate for every CAV: the demo CA made if missing, each
    vehicle without a certificate there issued one."""
    from gevbev_core.trust import init_ca, issue
    from gevbev_core.trust.keystore import vehicle_ids

    if not (directory / "ca.key").is_file():
        init_ca(directory)
    have = set(vehicle_ids(directory))
    for cav in cavs:
        if cav not in have:
            issue(directory, cav)
    return directory


def start_cav_node(
    group: ProcessGroup, cav: str, checkpoint: Path, where: Where | None = None, **params: object
) -> Child:
    """A cav_node process (/cav_<id>/cav_node) with one torch thread (the vehicles share this
    machine's cores); params are further ROS parameters (security, keys_dir, ...); where:
    its namespace and environment (the radio link)."""
    args = node_arguments(
        namespace=vehicle_namespace(cav),
        remaps=cav_remaps(cav),
        params={"cav_id": cav, "checkpoint": checkpoint, "threads": 1, **params},
    )
    return group.start(f"cav_{cav}", ["-m", "gevbev_ros.nodes.cav_node", *args], **(where or {}))


def start_ego_node(
    group: ProcessGroup, ego: str, coops: list[str], where: Where | None = None, **params: object
) -> Child:
    """The ego_node process (/cav_<ego>/ego_node); params are further ROS parameters
    (deadline_ms, u_ego, modes)."""
    modes = params.get("modes", list(MODES))
    args = node_arguments(
        namespace=vehicle_namespace(ego),
        remaps=ego_remaps(ego, coops, modes),  # type: ignore[arg-type]
        params={"ego_id": ego, "cavs": coops, **params},
    )
    return group.start("ego_node", ["-m", "gevbev_ros.nodes.ego_node", *args], **(where or {}))


def start_gt_monitor(
    group: ProcessGroup, ego: str, modes: Sequence[str] = MODES, where: Where | None = None
) -> Child:
    """The gt_monitor process scoring the ego's fused maps of `modes`."""
    args = node_arguments(
        remaps=monitor_remaps(ego, modes), params={"ego_id": ego, "modes": list(modes)}
    )
    return group.start("gt_monitor", ["-m", "gevbev_ros.nodes.gt_monitor", *args], **(where or {}))


def wait_metering(meter: Child, topics: Sequence[str], timeout_s: float = 60.0) -> None:
    """Until the cpm_meter `meter` has subscribed to every one of `topics` and its reader
    matched a writer there (call it once the publishing nodes are ready): it finds topics by
    polling the graph, and a volatile message written before the match would not be counted."""
    for topic in topics:
        if not meter.wait_for_line(f"cpm_meter: matched {topic} (", timeout_s):
            raise DemoError(
                f"{meter.name} did not match a publisher on {topic}:\n" + "\n".join(meter.lines)
            )


def wait_ready(children: list[Child], timeout_s: float = 120.0) -> None:
    """Every child printed its "... ready" line (nodes load torch and the model first)."""
    for child in children:
        if not child.wait_for_line("ready", timeout_s):
            raise DemoError(f"{child.name} did not start:\n" + "\n".join(child.lines))


def _wait_idle(meter: Any, config: DemoConfig, started: float) -> None:
    """After the bag: wait until the meter saw no new CPM message for deadline + 3 s (1.5 s
    after a lock-step replay: the last frame is complete when bag_play ends)."""
    quiet_s = 1.5 if config.rate is None else config.deadline_ms / 1000.0 + 3.0
    last_change, last_count = time.monotonic(), -1
    while time.monotonic() - started < config.timeout_s:
        counts = [m.group(1) for line in list(meter.lines) if (m := _METER_LINE.match(line))]
        count = int(counts[-1]) if counts else 0
        if count != last_count:
            last_change, last_count = time.monotonic(), count
        if time.monotonic() - last_change > quiet_s:
            return
        time.sleep(0.2)


_METER_LINE = re.compile(r"cpm_meter: (\d+) msgs")


def node_final(lines: Any, node: str = "cav_node") -> dict[str, Any]:
    """The JSON of a node's last "<node> final: {...}" output line ({} if none)."""
    mark = f"{node} final: "
    for line in reversed(list(lines)):
        if mark in line:
            data: dict[str, Any] = json.loads(line.split(mark, 1)[1])
            return data
    return {}


def security_summary(
    mode: str, messages: list[dict[str, Any]], finals: list[dict[str, Any]]
) -> dict[str, Any]:
    """{mode, signature_bytes_per_msg (mean SecurityBlock bytes of the metered CPMs),
    signature_bytes_share (of all CPM bytes), rejected / flagged: {reason: count} summed over
    the nodes}."""
    cpms = [m for m in messages if SECURITY in m.get("layer_bytes", {})]
    sec = [m["layer_bytes"][SECURITY] for m in cpms]
    total = sum(m["bytes"] for m in cpms)
    out: dict[str, Any] = {
        "mode": mode,
        "signature_bytes_per_msg": float(np.mean(sec)) if sec else None,
        "signature_bytes_share": sum(sec) / total if total else None,
        "cpm_messages": len(cpms),
    }
    for kind in ("rejected", "flagged"):
        counts: dict[str, int] = {}
        for f in finals:
            for reason, n in f.get("security", {}).get(kind, {}).items():
                counts[reason] = counts.get(reason, 0) + n
        out[kind] = dict(sorted(counts.items()))
    return out


def summarize(
    messages: list[dict[str, Any]],
    finals: list[dict[str, Any]],
    *,
    frames: int,
    cavs: list[str],
    scores: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The demo's figures from the meter's records, the nodes' final counters and the
    gt_monitor's final scores (IoU_all pooled over the frames; None without them)."""
    responses = [m for m in messages if m["msgtype"].endswith("/CpmResponse")]
    stats = [m for m in messages if m["msgtype"].endswith("/FusionStats")]
    evaluations = [m for m in messages if m["msgtype"].endswith("/MapEvaluation")]
    requests = [m for m in messages if m["msgtype"].endswith("/CpmRequest")]
    bytes_per_frame: dict[str, dict[str, float]] = {layer: {} for layer in LAYERS}
    paper_per_frame: dict[str, dict[str, float]] = {layer: {} for layer in LAYERS}
    for mode in MODES:
        rs = [m for m in responses if m["mode"] == mode]
        for layer in LAYERS:
            bytes_per_frame[layer][mode] = sum(m["layer_bytes"][layer] for m in rs) / frames
            paper_per_frame[layer][mode] = 8 * sum(m["layer_cells"][layer] for m in rs) / frames
    # IoU_all pooled over the frames (`gevbev eval`'s headline) and the mean of the per-frame
    # IoUs (the GevBEV reference code's figure), both from gt_monitor's final
    iou, iou_mean, iou_ego, iou_ego_mean = {}, {}, {}, {}
    for layer in LAYERS:
        iou[layer] = {m: monitor_score(scores, "iou_all", m, f"iou_{layer}") for m in MODES}
        iou_mean[layer] = {
            m: monitor_score(scores, "iou_all_frame_mean", m, f"iou_{layer}") for m in MODES
        }
        ego_key = f"iou_{layer}_ego_only"
        iou_ego[layer] = monitor_score(scores, "iou_all", MODES[1], ego_key)
        iou_ego_mean[layer] = monitor_score(scores, "iou_all_frame_mean", MODES[1], ego_key)
    primary = [s for s in stats if s["mode"] == MODES[1]]
    stage_two = {
        "bytes_per_frame": sum(
            m["layer_bytes"].get(STAGE_TWO, 0) for m in responses if m["mode"] == MODES[1]
        )
        / frames,
        "keypoints_per_frame": sum(s["extra"].get("keypoints_used", 0) for s in primary) / frames,
        "boxes_refined_per_frame": sum(s["extra"].get("boxes_refined", 0) for s in primary)
        / frames,
    }
    latency = [s["extra"]["latency_ms"] for s in stats]
    drops = sum(f.get("counters", {}).get("dropped_stale", 0) for f in finals)
    processing = [t for f in finals for t in f.get("processing_ms", [])]
    return {
        "frames": frames,
        "cavs": cavs,
        "ego": cavs[0],
        "bytes_per_frame": bytes_per_frame,
        "paper_bytes_per_frame": paper_per_frame,
        "request_bytes_per_frame": sum(m["bytes"] for m in requests) / frames,
        "stage_two": stage_two,
        "iou_fused": {layer: iou[layer]["cpm_all"] for layer in LAYERS},
        "iou_fused_by_mode": iou,
        "iou_ego_only": iou_ego,
        "iou_fused_by_mode_frame_mean": iou_mean,
        "iou_ego_only_frame_mean": iou_ego_mean,
        "latency_ms": _percentiles(latency),
        "inference_ms": _percentiles(processing),
        "drops": drops,
        "responses": len(responses),
        "fused_frames": len([s for s in stats if s["mode"] == MODES[1]]),
        "evaluated_frames": len([s for s in evaluations if s["mode"] == MODES[1]]),
        # evaluations with every IoU (fused and ego-only, both layers): a missing input of
        # the gt_monitor leaves a NaN, and that frame out of the means
        "evaluations": len(evaluations),
        "evaluations_complete": sum(
            all(math.isfinite(v) for k, v in s["extra"].items() if k.startswith("iou_"))
            for s in evaluations
        ),
        "late": sum(s["extra"]["late"] for s in stats),
        "missing": sum(len(s["extra"]["missing"]) for s in stats),
        "node_counters": {f.get("cav_id", "?"): f.get("counters", {}) for f in finals},
    }


def _seq_of(record: dict[str, Any]) -> int:
    return int(record.get("extra", {}).get("request_seq", -1))


def monitor_score(scores: dict[str, Any] | None, kind: str, mode: str, key: str) -> float | None:
    """One figure of gt_monitor's final ({kind: {mode: {MapEvaluation field: %}}}, kind
    iou_all or iou_all_frame_mean); None when it is missing or NaN (nothing scored)."""
    value = (scores or {}).get(kind, {}).get(mode, {}).get(key)
    return float(value) if value is not None and math.isfinite(value) else None


def _percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p90": None, "max": None}
    a = np.asarray(values, np.float64)
    return {
        "p50": float(np.percentile(a, 50)),
        "p90": float(np.percentile(a, 90)),
        "max": float(a.max()),
    }


def fmt_or_na(value: float | None, spec: str = ",.0f") -> str:
    """format(value, spec), or "n/a" for a figure that could not be measured."""
    return "n/a" if value is None else format(value, spec)


def print_table(r: dict[str, Any]) -> None:
    num = fmt_or_na
    print(
        f"\nCPM bytes per frame on the wire (meter), {r['frames']} frames, ego {r['ego']}, "
        f"cooperative CAVs {', '.join(r['cavs'][1:])} (summed):"
    )
    print(
        f"{'layer':<8}{'share-all':>14}{'CPM_all':>14}{'CPM_road':>14}   paper count "
        "(8 B/cell) share-all / CPM_all / CPM_road"
    )
    for layer in LAYERS:
        b, p = r["bytes_per_frame"][layer], r["paper_bytes_per_frame"][layer]
        print(
            f"{layer:<8}{num(b['share_all']):>14}{num(b['cpm_all']):>14}"
            f"{num(b['cpm_road']):>14}   {num(p['share_all'])} / {num(p['cpm_all'])} / "
            f"{num(p['cpm_road'])}"
        )
    s2 = r["stage_two"]
    print(
        f"stage two (CPM_all responses): proposals + keypoints {num(s2['bytes_per_frame'])} B "
        f"per frame; {num(s2['boxes_refined_per_frame'], '.1f')} fused boxes refined per frame "
        f"from {num(s2['keypoints_per_frame'])} keypoints"
    )
    print(
        f"\nIoU_all (%) vs ground truth, pooled over the frames as `gevbev eval` "
        f"({r['evaluations_complete']} of {r['evaluations']} evaluations complete):"
    )
    print(f"{'layer':<8}{'ego only':>10}{'share-all':>11}{'CPM_all':>10}{'CPM_road':>10}")
    for layer in LAYERS:
        m = r["iou_fused_by_mode"][layer]
        print(
            f"{layer:<8}{num(r['iou_ego_only'][layer], '.1f'):>10}"
            f"{num(m['share_all'], '.1f'):>11}{num(m['cpm_all'], '.1f'):>10}"
            f"{num(m['cpm_road'], '.1f'):>10}"
        )
    lat, inf = r["latency_ms"], r["inference_ms"]
    print(
        f"\nlatency request -> fused map (ms): p50 {num(lat['p50'], '.1f')}, p90 "
        f"{num(lat['p90'], '.1f')}, max {num(lat['max'], '.1f')}; model inference per CAV "
        f"frame (ms): p50 {num(inf['p50'])}, p90 {num(inf['p90'])}"
    )
    sec = r.get("security")
    if sec:
        print(
            f"security {sec['mode']}: SecurityBlock {num(sec['signature_bytes_per_msg'])} B per "
            f"CPM message on average ({num(100 * (sec['signature_bytes_share'] or 0), '.1f')} % "
            f"of the CPM bytes, {sec['cpm_messages']} messages); refused "
            f"{sec['rejected'] or 'none'}"
        )
    print(
        f"frames fused {r['fused_frames']}/{r['frames']}, responses {r['responses']}, late "
        f"{r['late']}, missing {r['missing']}, dropped clouds {r['drops']}; processes "
        f"{r['exit_codes']}; stale shm files {len(r['stale_shm_files'])}; {r['pacing']} "
        f"replay, {r['lockstep_stalls']} stalls; {r['seconds']} s"
    )
