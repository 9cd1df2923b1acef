"""Byte accounting of messages as received raw from DDS (no Node here: the cpm_meter uses it)."""

from __future__ import annotations

import csv
import fnmatch
import json
import struct
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

CPM_REQUEST = "gevbev_msgs/msg/CpmRequest"
CPM_RESPONSE = "gevbev_msgs/msg/CpmResponse"
FUSION_STATS = "gevbev_msgs/msg/FusionStats"
MAP_EVALUATION = "gevbev_msgs/msg/MapEvaluation"
LAYERS = ("road", "object")
#: The response's stage-two part: proposals and keypoints (no paper count: the paper gives none).
STAGE_TWO = "stage_two"
#: A CPM's SecurityBlock (signature, certificate or its digest; docs/security.md).
SECURITY = "security"


@dataclass
class MeterRecord:
    """One received message: exact wire bytes; for CPMs the per-layer and paper-count bytes."""

    topic: str
    msgtype: str
    stamp_ns: int  # header stamp (the frame), -1 if the type has no leading Header
    bytes: int
    sender: str = ""
    layer_bytes: dict[str, int] = field(default_factory=dict)
    layer_cells: dict[str, int] = field(default_factory=dict)
    mode: str = ""  # CPM request mode: cpm_all, cpm_road, share_all
    extra: dict[str, Any] = field(default_factory=dict)  # FusionStats / MapEvaluation fields
    received_s: float = 0.0  # wall clock (time.time()) when the meter received it

    @property
    def paper_bytes(self) -> dict[str, int]:
        """The paper's count: 8 bytes per shared cell, positions not counted."""
        return {layer: 8 * n for layer, n in self.layer_cells.items()}


def header_stamp_ns(raw: bytes) -> int:
    """Stamp of a CDR message whose first field is std_msgs/Header, else -1."""
    if len(raw) < 12 or raw[1] not in (0, 1):
        return -1
    sec, nanosec = struct.unpack("<iI" if raw[1] == 1 else ">iI", raw[4:12])
    return sec * 1_000_000_000 + nanosec


def starts_with_header(msg_class: Any) -> bool:
    """True when the type's first field is a std_msgs/Header (its stamp names the frame)."""
    fields = iter(msg_class.get_fields_and_field_types().items())
    first = next(fields, None)
    return first is not None and first[1] == "std_msgs/Header"


def request_mode(strategy: int, u_threshold: float) -> str:
    """The ego node's request modes: share_all asks for every cell (u >= 0 everywhere)."""
    if strategy == 1:
        return "cpm_road"
    return "share_all" if u_threshold <= 0.0 else "cpm_all"


def measure(
    topic: str,
    msgtype: str,
    raw: bytes,
    msg_class: Any = None,
    modes: dict[tuple[str, int], str] | None = None,
) -> MeterRecord:
    """Record of one raw message; CPM messages are decoded for their per-layer breakdown.

    Layer bytes are the standalone CDR size of the layer's part (CellEvidence of a response,
    the packed mask of a request; the SecurityBlock of either) without the 4-byte
    encapsulation header.
    """
    stamped = msg_class is not None and starts_with_header(msg_class)
    record = MeterRecord(topic, msgtype, header_stamp_ns(raw) if stamped else -1, len(raw))
    if msgtype not in (CPM_REQUEST, CPM_RESPONSE, FUSION_STATS, MAP_EVALUATION) or not msg_class:
        return record
    from rclpy.serialization import deserialize_message, serialize_message

    from gevbev_ros.bridge.cpm import wire_size

    msg = deserialize_message(raw, msg_class)
    modes = {} if modes is None else modes
    if msgtype == CPM_RESPONSE:
        record.sender = msg.sender_id
        record.mode = modes.get((msg.ego_id, int(msg.request_seq)), "")
        record.extra = {
            "request_seq": int(msg.request_seq),
            "ego_id": msg.ego_id,
            "cells_omitted": int(msg.road_omitted) + int(msg.object_omitted),
            "keypoints_omitted": bool(msg.keypoints_omitted),
        }
        size = wire_size(msg, len(raw))  # as the ego_node counts what it received
        record.layer_bytes = {
            "road": size.road, "object": size.object, STAGE_TWO: size.stage_two,
            SECURITY: size.security,
        }  # fmt: skip
        record.layer_cells = {layer: int(getattr(msg, layer).num_cells) for layer in LAYERS}
    elif msgtype == CPM_REQUEST:
        record.sender = msg.ego_id
        record.mode = request_mode(int(msg.strategy), float(msg.u_threshold))
        modes[(msg.ego_id, int(msg.seq))] = record.mode
        record.layer_bytes = {"road": len(msg.road_mask), "object": len(msg.object_mask)}
        record.layer_bytes[SECURITY] = len(serialize_message(msg.security)) - 4
        record.layer_cells = {"road": int(msg.road_count), "object": int(msg.object_count)}
        record.extra = {"byte_budget": int(msg.byte_budget)}
    elif msgtype == MAP_EVALUATION:
        record.sender = msg.ego_id
        record.mode = msg.mode
        record.extra = {
            "iou_road": float(msg.iou_road),
            "iou_object": float(msg.iou_object),
            "iou_road_ego_only": float(msg.iou_road_ego_only),
            "iou_object_ego_only": float(msg.iou_object_ego_only),
        }
    else:
        record.sender = msg.ego_id
        record.mode = msg.mode
        record.extra = {
            "request_seq": int(msg.request_seq),
            "latency_ms": float(msg.latency_ms),
            "late": int(msg.responses_late),
            "invalid": int(msg.responses_invalid),
            "missing": list(msg.missing),
            "senders": list(msg.senders),
            "response_bytes": [int(v) for v in msg.response_bytes],
            "object_cells": [int(v) for v in msg.object_cells],
            "security_bytes": [int(v) for v in msg.security_bytes],
            "rejected": int(msg.responses_rejected),
            "keypoints_used": int(msg.keypoints_used),
            "boxes_refined": int(msg.boxes_refined),
            "byte_budget": int(msg.byte_budget),
            "cells_omitted": [int(v) for v in msg.cells_omitted],
        }
    return record


def matches(topic: str, patterns: list[str]) -> bool:
    return any(fnmatch.fnmatchcase(topic, p) for p in patterns)


@dataclass
class TopicSummary:
    topic: str
    msgtype: str
    messages: int
    frames: int
    bytes_total: int
    bytes_per_message: float
    bytes_per_frame: float
    layer_bytes_per_frame: dict[str, float]
    paper_bytes_per_frame: dict[str, float]


def summarize(records: list[MeterRecord]) -> list[TopicSummary]:
    """Per topic: counts, total bytes, bytes per message and per frame (distinct stamps)."""
    by_topic: dict[str, list[MeterRecord]] = defaultdict(list)
    for rec in records:
        by_topic[rec.topic].append(rec)
    out = []
    for topic in sorted(by_topic):
        recs = by_topic[topic]
        stamps = {r.stamp_ns for r in recs if r.stamp_ns >= 0}
        frames = len(stamps) if stamps else len(recs)  # unstamped types: one message a frame
        total = sum(r.bytes for r in recs)
        layers = sorted({k for r in recs for k in r.layer_bytes})
        out.append(
            TopicSummary(
                topic=topic,
                msgtype=recs[0].msgtype,
                messages=len(recs),
                frames=frames,
                bytes_total=total,
                bytes_per_message=total / len(recs),
                bytes_per_frame=total / frames,
                layer_bytes_per_frame={
                    k: sum(r.layer_bytes.get(k, 0) for r in recs) / frames for k in layers
                },
                paper_bytes_per_frame={
                    k: sum(r.paper_bytes.get(k, 0) for r in recs) / frames for k in layers
                },
            )
        )
    return out


def format_table(summaries: list[TopicSummary]) -> str:
    """Fixed-width table of topic summaries (bytes per frame, with per-layer CPM columns)."""
    head = f"{'topic':<34} {'msgs':>5} {'frames':>6} {'B/msg':>10} {'B/frame':>10}  layers"
    lines = [head, "-" * len(head)]
    for s in summaries:
        layers = "  ".join(
            f"{k} {v:,.0f}"
            + (f" (paper {s.paper_bytes_per_frame[k]:,.0f})" if k in LAYERS else "")
            for k, v in s.layer_bytes_per_frame.items()
        )
        lines.append(
            f"{s.topic:<34} {s.messages:>5} {s.frames:>6} {s.bytes_per_message:>10,.0f} "
            f"{s.bytes_per_frame:>10,.0f}  {layers}"
        )
    return "\n".join(lines)


def write_csv(records: list[MeterRecord], path: Path) -> None:
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(
            ["topic", "msgtype", "stamp_ns", "sender", "bytes"]
            + [f"{kind}_{layer}" for kind in ("bytes", "cells", "paper") for layer in LAYERS]
            + [f"bytes_{STAGE_TWO}", f"bytes_{SECURITY}"]
        )
        for r in records:
            writer.writerow(
                [r.topic, r.msgtype, r.stamp_ns, r.sender, r.bytes]
                + [r.layer_bytes.get(layer, "") for layer in LAYERS]
                + [r.layer_cells.get(layer, "") for layer in LAYERS]
                + [r.paper_bytes.get(layer, "") for layer in LAYERS]
                + [r.layer_bytes.get(STAGE_TWO, ""), r.layer_bytes.get(SECURITY, "")]
            )


def write_json(records: list[MeterRecord], path: Path) -> None:
    data = {
        "summary": [asdict(s) for s in summarize(records)],
        "messages": [asdict(r) for r in records],
    }
    path.write_text(json.dumps(data, indent=1))
