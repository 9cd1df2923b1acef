"""`gevbev demo --link`: the demo with every vehicle its own network host on a radio link.

Per vehicle, inside its namespace (gevbev_ros.link.netns): its cav_node, its own sensor
replay (bag_play of its topics only, over its loopback) and a cpm_meter of the CPMs it
publishes; the ego vehicle also runs the ego_node and the gt_monitor (ground truth is the
ego's, replayed by its player). Only CPM requests and responses and DDS discovery cross the
link. Each request mode runs as its own pass over the bag (a fresh stack on the same link),
so a mode's latency, deadline and bytes on the link are its own.

Pacing: the players replay lock-step, stepped by this orchestrator over their stdin: frame k
goes first to every cooperative CAV, then, once their maps of frame k are out, to the ego;
so a request never waits for a CAV's inference (the latency is link + answer + fusion).
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gevbev_ros.demo import (
    LAYERS,
    MODES,
    DemoConfig,
    DemoError,
    Where,
    demo_inputs,
    fmt_or_na,
    monitor_score,
    node_final,
    start_cav_node,
    start_ego_node,
    start_gt_monitor,
    wait_metering,
    wait_ready,
)
from gevbev_ros.link.netns import Link, LinkSpec
from gevbev_ros.link.profile import HEARTBEAT_MS, PACKET_RADIO, VehicleProfile
from gevbev_ros.procs import Child, ProcessGroup
from gevbev_ros.rosenv import random_domain_id, ros_environment
from gevbev_ros.topics import CPM_REQUEST, vehicle_namespace

__all__ = ["LinkDemoConfig", "pass_summary", "run_link_demo"]


@dataclass(frozen=True)
class LinkDemoConfig:
    """The radio link of a demo: its spec, the DDS datagram size and reliable writers'
    heartbeat period (VehicleProfile), the request modes run (one pass each), the CPM QoS
    reliability (reliable | best_effort) and whether the ego asks for rate-adaptive answers (a
    byte budget per response). Faults (tests): cut = (CAV, k, m): its radio goes down before
    frame k and up again before frame m; restart = (CAV, k): its cav_node is killed before
    frame k and started again (frame k waits until it is up)."""

    spec: LinkSpec
    packet_bytes: int = PACKET_RADIO
    heartbeat_ms: int = HEARTBEAT_MS
    modes: tuple[str, ...] = MODES
    reliability: str = "reliable"
    adaptive: bool = False
    frame_timeout_s: float = 60.0
    cut: tuple[str, int, int] | None = None
    restart: tuple[str, int] | None = None


def run_link_demo(config: DemoConfig, link: LinkDemoConfig) -> dict[str, Any]:
    """Make the link, run one pass per mode on it, tear it down; the results."""
    ckpt, cavs, frames = demo_inputs(config)
    started = time.monotonic()
    by_mode: dict[str, Any] = {}
    with Link(link.spec, cavs) as net:
        for mode in link.modes:
            print(f"gevbev demo --link: pass {mode} ...", flush=True)
            by_mode[mode] = run_pass(
                config, link=link, net=net, mode=mode, ckpt=ckpt, cavs=cavs, frames=frames
            )
            print(f"gevbev demo --link: {mode}: {_one_line(by_mode[mode])}", flush=True)
    result = {
        "bag": str(config.bag),
        "checkpoint": str(ckpt),
        "frames": frames,
        "cavs": cavs,
        "ego": cavs[0],
        "deadline_ms": config.deadline_ms,
        "link": {
            "rate_mbit": link.spec.rate_mbit,
            "loss": link.spec.loss,
            "queue_ms": link.spec.queue_ms,
            "packet_bytes": link.packet_bytes,
            "heartbeat_ms": link.heartbeat_ms,
            "reliability": link.reliability,
            "adaptive": link.adaptive,
        },
        "by_mode": by_mode,
        "seconds": round(time.monotonic() - started, 1),
    }
    if config.json_out is not None:
        config.json_out.write_text(json.dumps(result, indent=1))
    return result


def run_pass(
    config: DemoConfig,
    *,
    link: LinkDemoConfig,
    net: Link,
    mode: str,
    ckpt: Path,
    cavs: list[str],
    frames: int,
) -> dict[str, Any]:
    """One mode over the bag on the link: start every vehicle's stack, step the frames, stop;
    the pass's figures (pass_summary)."""
    ego, coops = cavs[0], cavs[1:]
    domain = config.domain_id if config.domain_id is not None else random_domain_id()
    base = ros_environment(domain_id=domain)
    group = ProcessGroup(base, echo=config.echo)
    with tempfile.TemporaryDirectory(prefix="gevbev-link-") as tmp:
        where: dict[str, Where] = {}
        crossing = cpm_topics(cavs)
        for cav in cavs:
            radio = net.radios[cav]
            profile = VehicleProfile(
                radio.address, link.packet_bytes, link.heartbeat_ms, cpm_topics=crossing
            )
            env = dict(base)
            env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile.write(Path(tmp) / f"{cav}.xml"))
            env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
            env["PYTHONUNBUFFERED"] = "1"
            where[cav] = {"prefix": net.exec_prefix(cav), "env": env}
        best_effort = link.reliability == "best_effort"
        meters = {
            cav: _start_meter(
                group,
                cav,
                Path(tmp) / f"meter_{cav}.json",
                where[cav],
                is_ego=cav == ego,
                best_effort=best_effort,
            )
            for cav in cavs
        }
        try:

            def cav_node(c: str) -> Child:
                return start_cav_node(
                    group, c, ckpt, where[c], cpm_reliability=link.reliability,
                    cpm_lifespan_ms=config.deadline_ms,
                )  # fmt: skip

            nodes = [cav_node(c) for c in cavs]
            ego_node = start_ego_node(
                group, ego, coops, where[ego], deadline_ms=config.deadline_ms,
                u_ego=config.u_ego, checkpoint=ckpt, modes=[mode],
                cpm_reliability=link.reliability, adaptive_budget=link.adaptive,
                link_rate_mbit=link.spec.rate_mbit,
            )  # fmt: skip
            monitor = start_gt_monitor(group, ego, [mode], where[ego])
            wait_ready([*meters.values(), *nodes, ego_node, monitor])
            for cav, meter in meters.items():
                wait_metering(meter, _meter_topics(cav, is_ego=cav == ego))
            players = {
                c: _start_player(group, config.bag, c, coops=coops if c == ego else None,
                                 where=where[c])
                for c in cavs
            }  # fmt: skip
            for player in players.values():
                if not player.wait_for_line("bag_play: stepping", 120.0):
                    raise DemoError(f"{player.name} did not start:\n" + "\n".join(player.lines))
            before = net.tx_bytes()
            t0 = time.monotonic()
            killed = None
            for k in range(1, frames + 1):
                if link.cut is not None and k in link.cut[1:]:
                    net.cut(link.cut[0], down=k == link.cut[1])
                if link.restart is not None and k == link.restart[1]:
                    cav = link.restart[0]
                    killed = next(n for n in nodes if n.name == f"cav_{cav}")
                    peers = _node_peers(cav)
                    seen = {t: _matches(list(players[cav].lines), t) for t in peers}
                    killed.proc.kill()
                    killed.proc.wait(10)
                    killed.name += "_killed"  # its exit code apart from the new one's
                    nodes.append(cav_node(cav))
                    wait_ready(nodes[-1:])
                    _wait_matched(players[cav], nodes[-1], seen, link.frame_timeout_s)
                for c in coops:
                    players[c].send("next")
                for c in coops:
                    _wait_frame(players[c], k, link.frame_timeout_s)
                players[ego].send("next")
                _wait_frame(players[ego], k, link.frame_timeout_s + config.deadline_ms / 1000)
            replay_s = time.monotonic() - t0
            after = net.tx_bytes()
            for player in players.values():
                assert player.proc.stdin is not None
                player.proc.stdin.close()
            for player in players.values():
                player.proc.wait(30)
            time.sleep(0.5)  # the meters' last records
        finally:
            codes = group.stop_all()
        bad = {n: c for n, c in codes.items() if c != 0 and not (killed and n == killed.name)}
        if bad:
            by_name = {c.name: c for c in group.children if c is not killed}
            tails = "\n".join(
                f"--- {n} (exit {c}):\n" + "\n".join(list(by_name[n].lines)[-20:])
                for n, c in bad.items()
            )
            raise DemoError(f"processes exited with errors: {bad}\n{tails}")
        records = []
        for cav in cavs:
            records += json.loads((Path(tmp) / f"meter_{cav}.json").read_text())["messages"]
    tx = {v: after[v] - before[v] for v in cavs}
    scores = node_final(monitor.lines, "gt_monitor")
    out = pass_summary(
        records, mode, frames=frames, expected=len(coops), tx_bytes=tx, scores=scores,
        deadline_ms=config.deadline_ms,
    )  # fmt: skip
    finals = [node_final(n.lines) for n in nodes if n is not killed]
    _add_answers(out["per_frame"], finals, ego)
    answer = [t for f in finals for t in f.get("answer_ms", [])]
    out["answer_ms"] = {  # a CAV's request received -> response published (CPU, not link)
        "p50": float(np.percentile(answer, 50)) if answer else None,
        "p90": float(np.percentile(answer, 90)) if answer else None,
    }
    stages: dict[str, list[float]] = {}
    for f in finals:
        for stage, times in f.get("answer_stages_ms", {}).items():
            stages.setdefault(stage, []).extend(times)
    out["answer_stages_ms_p50"] = {s: float(np.percentile(t, 50)) for s, t in stages.items() if t}
    # requests whose CAVs' part (request -> answer published) alone filled the budget's target
    ego_counters = node_final(ego_node.lines, "ego_node").get("counters", {})
    out["budget_cpu_bound"] = int(ego_counters.get("budget_cpu_bound", 0))
    out["replay_s"] = round(replay_s, 2)
    out["domain_id"] = domain
    out["dropped_packets"] = net.dropped()
    return out


def _add_answers(per_frame: list[dict[str, Any]], finals: list[dict[str, Any]], ego: str) -> None:
    """Each frame's `answers`: per CAV that published an answer to the ego's request of that
    frame, its request -> published time (ms, CPU not link), that time by stage (AnswerTimes)
    and its wire bytes (the CAVs' final reports), so a missed deadline can be told apart: a
    slow answer or a slow link."""
    by_seq: dict[int, dict[str, dict[str, Any]]] = {}
    for f in finals:
        stages = f.get("answer_stages_ms", {})
        for i, ((ego_id, seq, size), ms) in enumerate(
            zip(f.get("published_responses", []), f.get("answer_ms", []), strict=False)
        ):
            if ego_id == ego:
                by_seq.setdefault(int(seq), {})[f["cav_id"]] = {
                    "answer_ms": round(float(ms), 2), "bytes": int(size),
                    "stages_ms": {k: round(float(v[i]), 2) for k, v in stages.items()},
                }  # fmt: skip
    for frame in per_frame:
        frame["answers"] = by_seq.get(frame["request_seq"], {})


def pass_summary(
    records: Sequence[dict[str, Any]],
    mode: str,
    *,
    frames: int,
    expected: int,
    tx_bytes: dict[str, int],
    deadline_ms: float,
    scores: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """A pass's figures from its meters' records, the radios' byte counters and the
    gt_monitor's final `scores` (IoU_all pooled over the frames, the per-frame mean beside).

    latency_ms: request published -> fused map published (FusionStats), p50/p90 over the
    frames fused; deadline_met: the fraction of the pass's requests fused complete (every
    expected CAV's answer fused: none missing, late or invalid) before the deadline (a request
    without stats counts as not met); fused_in_time: the stricter fraction of requests fused
    complete whose fused map was also published within the deadline (the fusion after the
    last answer counted); bytes_on_link: what every radio sent during the replay; cpm_bytes:
    the meters' CPM bytes (requests as sent once, responses as published)."""
    stats = [r for r in records if r["msgtype"].endswith("/FusionStats")]
    evaluations = [r for r in records if r["msgtype"].endswith("/MapEvaluation")]
    requests = [r for r in records if r["msgtype"].endswith("/CpmRequest")]
    responses = [r for r in records if r["msgtype"].endswith("/CpmResponse")]
    latency = np.asarray([s["extra"]["latency_ms"] for s in stats], np.float64)
    complete = [
        len(s["extra"]["senders"]) == expected
        and not s["extra"]["missing"]
        and s["extra"]["invalid"] == 0
        for s in stats
    ]
    n_requests = max(len(requests), len(stats), 1)
    in_time = sum(c and t <= deadline_ms for c, t in zip(complete, latency, strict=True))

    def score(kind: str, key: str) -> float | None:
        return monitor_score(scores, kind, mode, key)

    return {
        "requests": len(requests),
        "fused": len(stats),
        "complete": int(sum(complete)),
        "deadline_met": sum(complete) / n_requests,
        "fused_in_time": in_time / n_requests,
        "late": int(sum(s["extra"]["late"] for s in stats)),
        "latency_ms": {
            "p50": float(np.percentile(latency, 50)) if latency.size else None,
            "p90": float(np.percentile(latency, 90)) if latency.size else None,
            "max": float(latency.max()) if latency.size else None,
        },
        "bytes_on_link": int(sum(tx_bytes.values())),
        "bytes_on_link_by_vehicle": tx_bytes,
        "cpm_bytes": int(sum(r["bytes"] for r in requests + responses)),
        "request_bytes": int(sum(r["bytes"] for r in requests)),
        "response_bytes": int(sum(r["bytes"] for r in responses)),
        "responses": len(responses),
        "response_bytes_per_frame": {
            layer: sum(r["layer_bytes"].get(layer, 0) for r in responses) / max(frames, 1)
            for layer in LAYERS
        },
        "byte_budget": [int(r["extra"].get("byte_budget", 0)) for r in requests],
        "cells_omitted_per_response": (
            sum(r["extra"].get("cells_omitted", 0) for r in responses) / max(len(responses), 1)
        ),
        "cells_per_response": sum(sum(r["layer_cells"].values()) for r in responses)
        / max(len(responses), 1),
        "iou_all": {layer: score("iou_all", f"iou_{layer}") for layer in LAYERS},
        "iou_ego_only": {layer: score("iou_all", f"iou_{layer}_ego_only") for layer in LAYERS},
        "iou_all_frame_mean": {
            layer: score("iou_all_frame_mean", f"iou_{layer}") for layer in LAYERS
        },
        "iou_ego_only_frame_mean": {
            layer: score("iou_all_frame_mean", f"iou_{layer}_ego_only") for layer in LAYERS
        },
        "evaluated": len(evaluations),
        "per_frame": [
            {
                "stamp_ns": s["stamp_ns"],
                "request_seq": s["extra"]["request_seq"],
                "senders": s["extra"]["senders"],
                "missing": s["extra"]["missing"],
                "latency_ms": s["extra"]["latency_ms"],
            }
            for s in sorted(stats, key=lambda s: s["stamp_ns"])
        ],
    }


def cpm_topics(cavs: list[str]) -> tuple[str, ...]:
    """The topics that cross the link: the ego's requests and every CAV's responses."""
    return (CPM_REQUEST, *(f"{vehicle_namespace(c)}/cpm/response" for c in cavs))


def _meter_topics(cav: str, *, is_ego: bool) -> list[str]:
    """The topics one vehicle's cpm_meter counts (see _start_meter)."""
    if is_ego:
        return [CPM_REQUEST, "/ego/stats", "/ego/evaluation"]
    return [f"{vehicle_namespace(cav)}/cpm/response"]


def _start_meter(
    group: ProcessGroup, cav: str, out: Path, where: Where, *, is_ego: bool, best_effort: bool
) -> Child:
    """The cpm_meter of one vehicle: the CPMs it publishes (the ego: its requests, stats and
    evaluations; a CAV: its responses), all on its own loopback, none across the link."""
    topics = _meter_topics(cav, is_ego=is_ego)
    args = ["-m", "gevbev_ros.nodes.cpm_meter", "--json", str(out), "--topics", *topics]
    if best_effort:  # a reliable reader does not match a best-effort writer
        args.append("--best-effort")
    return group.start(f"cpm_meter_{cav}", args, **where)


def _start_player(
    group: ProcessGroup, bag: Path, cav: str, *, coops: list[str] | None, where: Where
) -> Child:
    """bag_play of one vehicle's own topics (the ego's, coops given: also the ground truth),
    stepped by stdin; lock-step on the vehicle's own map (the ego's also on its stats). It
    starts once every topic it plays has a subscriber (/gt/road is latched: late ones get it)."""
    is_ego = coops is not None
    ns = vehicle_namespace(cav)
    topics = [f"{ns}/lidar/points", f"{ns}/pose"]
    lockstep = [f"{ns}/evidential_map"]
    if is_ego:
        topics += ["/gt/road", "/gt/objects"]
        lockstep.append("/ego/stats")
    args = [
        "-m", "gevbev_ros.nodes.bag_play", str(bag), "--topics", *topics,
        "--wait-subscribers", "30", "--wait-topics", *[t for t in topics if t != "/gt/road"],
        "--lockstep", *lockstep, "--lockstep-timeout", "120", "--step-stdin", "--quiet",
    ]  # fmt: skip
    if coops is not None:  # the CAVs' answers can reach the ego before the first request goes out
        args += ["--wait-graph", f"{CPM_REQUEST}=1:{len(coops) + 2}"]
        args += [f"{vehicle_namespace(c)}/cpm/response=1:2" for c in coops]
    return group.start(f"bag_play_{cav}", args, stdin=True, **where)


def _node_peers(cav: str) -> list[str]:
    """The topics on which the vehicle's player meets its cav_node: its inputs and its map."""
    ns = vehicle_namespace(cav)
    return [f"{ns}/lidar/points", f"{ns}/pose", f"{ns}/evidential_map"]


def _matches(lines: Sequence[str], topic: str) -> int:
    """How many new peers a player has reported on `topic` in its `lines`."""
    return sum(line == f"bag_play: matched {topic}" for line in lines)


def _wait_matched(player: Child, node: Child, seen: dict[str, int], timeout_s: float) -> None:
    """Wait until a restarted cav_node can take the next frame: the player matched a new peer
    on every topic of `seen` and the node's cloud input matched the player (a best-effort
    cloud sent before both ends matched is lost)."""
    end = time.monotonic() + timeout_s
    node_matched = "input points: publisher matched"
    node.wait_until(lambda ls: any(node_matched in x for x in ls), timeout_s)
    player.wait_until(
        lambda ls: all(_matches(ls, t) > n for t, n in seen.items()),
        max(end - time.monotonic(), 0.0),
    )
    lines = list(player.lines)
    lacking = [t for t, n in seen.items() if _matches(lines, t) <= n]
    if not any(node_matched in x for x in list(node.lines)):
        lacking.append(f"{node.name} input points")
    if lacking:
        raise DemoError(
            f"{player.name}: the restarted node did not match on {lacking} within "
            f"{timeout_s:.0f} s:\n" + "\n".join(lines[-20:])
        )


def _wait_frame(player: Child, k: int, timeout_s: float) -> None:
    """Wait until `player` printed its k-th 'frame done' line."""
    if player.wait_until(lambda ls: sum("bag_play: frame done" in x for x in ls) >= k, timeout_s):
        return
    raise DemoError(
        f"{player.name}: frame {k} not done within {timeout_s:.0f} s:\n"
        + "\n".join(list(player.lines)[-20:])
    )


def _one_line(p: dict[str, Any]) -> str:
    lat = p["latency_ms"]
    p50, p90 = fmt_or_na(lat["p50"], ".1f"), fmt_or_na(lat["p90"], ".1f")
    return (
        f"fused {p['fused']}/{p['requests']} ({p['complete']} complete), deadline met "
        f"{100 * p['deadline_met']:.0f} % ({100 * p['fused_in_time']:.0f} % with the fused "
        f"map out in time), latency p50 {p50} / p90 {p90} ms, "
        f"{p['bytes_on_link']:,} B on the link for {p['cpm_bytes']:,} B of CPMs"
    )


def print_link_table(r: dict[str, Any]) -> None:
    """The link demo's table: per mode latency, deadline met, bytes on the link, IoU."""
    link = r["link"]
    print(
        f"\nradio link {link['rate_mbit']:g} Mbit/s, loss {100 * link['loss']:g} %, DDS "
        f"datagrams <= {link['packet_bytes']:,} B, deadline {r['deadline_ms']:g} ms, "
        f"{r['frames']} frames, ego {r['ego']}, CAVs {', '.join(r['cavs'][1:])}:"
    )
    print(
        f"{'mode':<10}{'fused':>7}{'met %':>7}{'out %':>7}{'p50 ms':>8}{'p90 ms':>8}"
        f"{'link kB':>10}{'CPM kB':>9}{'IoU road':>10}{'IoU obj':>9}"
    )

    for mode, p in r["by_mode"].items():
        lat, iou = p["latency_ms"], p["iou_all"]
        print(
            f"{mode:<10}{p['fused']:>4}/{p['requests']:<2}{100 * p['deadline_met']:>7.0f}"
            f"{100 * p['fused_in_time']:>7.0f}"
            f"{fmt_or_na(lat['p50'], '.1f'):>8}{fmt_or_na(lat['p90'], '.1f'):>8}"
            f"{p['bytes_on_link'] / 1e3:>10,.1f}{p['cpm_bytes'] / 1e3:>9,.1f}"
            f"{fmt_or_na(iou['road'], '.1f'):>10}{fmt_or_na(iou['object'], '.1f'):>9}"
        )
    print(f"{r['seconds']} s")
