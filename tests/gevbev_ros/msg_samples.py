"""One distinctive instance of every gevbev_msgs type, for wire-format tests."""

from __future__ import annotations

from typing import Any

import numpy as np

from gevbev_ros.bridge.arrays import to_seq

MSG_TYPES = (
    "GridSpec",
    "EvidenceLayer",
    "EvidentialMap",
    "CellEvidence",
    "SecurityBlock",
    "CpmRequest",
    "CpmResponse",
    "BoxArray",
    "FusionStats",
    "MapEvaluation",
)


def _grid(m: Any) -> Any:
    g = m.GridSpec(resolution=0.4, width=250, height=250, origin_x=-50.0, origin_y=-50.0)
    return g


def _layer(m: Any, layer: int, n: int) -> Any:
    rng = np.random.default_rng(layer + n)
    return m.EvidenceLayer(
        layer=layer,
        nu=2.0,
        centers_xy=to_seq(rng.uniform(-50, 50, 2 * n), np.float32),
        evidence=to_seq(rng.uniform(0, 20, 2 * n), np.float32),
        sigmas=to_seq(rng.uniform(0.1, 2, 4 * n), np.float32),
        cell_index=to_seq(np.arange(0, 3 * n, 3), np.uint32),
        cell_evidence=to_seq(rng.uniform(0, 20, 2 * n), np.float32),
    )


def _cells(m: Any, n: int) -> Any:
    rng = np.random.default_rng(n)
    return m.CellEvidence(
        encoding=m.CellEvidence.ENCODING_FLOAT32,
        num_cells=n,
        cell_index=to_seq(np.sort(rng.choice(62500, n, replace=False)), np.uint32),
        evidence=to_seq(rng.uniform(0, 9, 2 * n), np.float32),
        compact=b"\x01\x02\x03",
    )


def _security(m: Any, certificate: bool) -> Any:
    rng = np.random.default_rng(11)
    b = m.SecurityBlock
    return b(
        signer=b.SIGNER_CERTIFICATE if certificate else b.SIGNER_DIGEST,
        certificate=to_seq(rng.integers(0, 256, 119 if certificate else 0), np.uint8),
        digest=to_seq(rng.integers(0, 256, 8), np.uint8),
        generation_time=1_700_000_000_123_456_789,
        signature=to_seq(rng.integers(0, 256, 64), np.uint8),
    )


def sample(name: str) -> Any:
    """A populated instance of gevbev_msgs/msg/<name>."""
    import gevbev_msgs.msg as m
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import Point, Pose, Quaternion
    from std_msgs.msg import Header

    header = Header(stamp=Time(sec=1700000000, nanosec=123456789), frame_id="cav_641/lidar")
    pose = Pose(position=Point(x=141.5, y=-388.25, z=1.9), orientation=Quaternion(z=0.6, w=0.8))
    if name == "GridSpec":
        return _grid(m)
    if name == "EvidenceLayer":
        return _layer(m, m.EvidenceLayer.LAYER_OBJECT, 500)
    if name == "EvidentialMap":
        return m.EvidentialMap(
            header=header,
            cav_id="641",
            sensor_pose=pose,
            grid=_grid(m),
            road=_layer(m, m.EvidenceLayer.LAYER_ROAD, 20000),
            object=_layer(m, m.EvidenceLayer.LAYER_OBJECT, 3000),
            processing_time=0.085,
        )
    if name == "CellEvidence":
        return _cells(m, 777)
    if name == "SecurityBlock":
        return _security(m, certificate=True)
    if name == "CpmRequest":
        mask = np.random.default_rng(3).integers(0, 256, 62500 // 8, dtype=np.uint8)
        return m.CpmRequest(
            header=header,
            ego_id="641",
            seq=42,
            ego_pose=pose,
            grid=_grid(m),
            u_threshold=0.5,
            strategy=m.CpmRequest.STRATEGY_ROAD,
            mask_encoding=m.CpmRequest.MASK_PACKED,
            road_count=int(np.unpackbits(mask).sum()),
            road_mask=to_seq(mask, np.uint8),
            object_count=3,
            object_mask=to_seq(np.array([7, 0, 0]), np.uint8),
            deadline=Time(sec=1700000000, nanosec=173456789),
            recipients=["650", "659"],
            security=_security(m, certificate=True),
        )
    if name == "CpmResponse":
        rng = np.random.default_rng(5)
        return m.CpmResponse(
            header=header,
            sender_id="650",
            ego_id="641",
            request_seq=42,
            sender_pose=pose,
            u_coop=1.0,
            road=_cells(m, 4000),
            object=_cells(m, 900),
            proposal_centers=to_seq(rng.normal(0, 20, 3 * 12), np.float32),
            proposal_sizes=to_seq(rng.uniform(1, 5, 3 * 12), np.float32),
            proposal_yaws=to_seq(rng.uniform(-3, 3, 12), np.float32),
            proposal_scores=to_seq(rng.uniform(0, 1, 12), np.float32),
            keypoint_feature_dim=32,
            keypoint_xyz=to_seq(rng.normal(0, 20, 3 * 300), np.float32),
            keypoint_features=to_seq(rng.normal(0, 1, 32 * 300), np.float32),
            security=_security(m, certificate=False),
        )
    if name == "BoxArray":
        rng = np.random.default_rng(7)
        return m.BoxArray(
            header=header,
            centers=to_seq(rng.normal(0, 20, 3 * 9), np.float32),
            sizes=to_seq(rng.uniform(1, 5, 3 * 9), np.float32),
            yaws=to_seq(rng.uniform(-3, 3, 9), np.float32),
            scores=to_seq(rng.uniform(0, 1, 9), np.float32),
            ids=to_seq(np.arange(9) - 1, np.int32),
            labels=to_seq(np.array([0, 1, 2, 3, 255, 0, 0, 1, 2]), np.uint8),
        )
    if name == "FusionStats":
        return m.FusionStats(
            header=header,
            ego_id="641",
            request_seq=42,
            mode="cpm_all",
            strategy=0,
            u_threshold=0.5,
            road_requested=1200,
            object_requested=300,
            senders=["650", "659"],
            response_bytes=to_seq(np.array([5100, 4300]), np.uint32),
            road_bytes=to_seq(np.array([3000, 2500]), np.uint32),
            object_bytes=to_seq(np.array([1900, 1600]), np.uint32),
            road_cells=to_seq(np.array([800, 700]), np.uint32),
            object_cells=to_seq(np.array([200, 150]), np.uint32),
            responses_late=1,
            responses_invalid=0,
            missing=["663"],
            latency_ms=12.5,
            security_bytes=to_seq(np.array([96, 96]), np.uint32),
            responses_rejected=3,
        )
    if name == "MapEvaluation":
        return m.MapEvaluation(
            header=header,
            ego_id="641",
            mode="cpm_road",
            iou_road=81.5,
            iou_object=float("nan"),
            iou_road_ego_only=74.0,
            iou_object_ego_only=float("nan"),
        )
    raise KeyError(name)


def msg_class(name: str) -> Any:
    import gevbev_msgs.msg as m

    return getattr(m, name)


def fields_equal(a: Any, b: Any) -> bool:
    """Recursive field equality of two rclpy messages (arrays compared element-wise)."""
    if hasattr(a, "get_fields_and_field_types"):
        return all(
            fields_equal(getattr(a, f), getattr(b, f)) for f in a.get_fields_and_field_types()
        )
    if isinstance(a, np.ndarray | list | tuple | bytes | bytearray) or hasattr(a, "tolist"):
        return bool(np.array_equal(np.asarray(a), np.asarray(b)))
    if isinstance(a, float) or isinstance(b, float):
        fa, fb = np.float32(a), np.float32(b)  # float32 fields hold rounded values
        return bool(fa == fb or (np.isnan(fa) and np.isnan(fb)))
    return bool(a == b)
