"""gevbev_core CPM data <-> gevbev_msgs CpmRequest / CpmResponse (validated both ways).

The only place that knows the wire encodings: cell evidence FLOAT32 / COMPACT, keypoints
FLOAT32 / COMPACT (encoded once per keypoint set by a KeypointPacker), request masks.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any, Literal

import numpy as np
from gevbev_msgs.msg import CellEvidence, CpmRequest, CpmResponse

from gevbev_core.cooperative.pending import Arrival, WireSize
from gevbev_core.cpm.encoding import (
    MaskEncoding,
    decode_compact,
    decode_request_mask,
    encode_compact,
    encode_request_mask,
    validate_float32,
)
from gevbev_core.cpm.keypoint_encoding import decode_keypoints, encode_keypoints
from gevbev_core.cpm.select import (
    CpmRequestData,
    CpmResponseData,
    LayerEvidence,
    Omitted,
    StageTwoShare,
    Strategy,
    is_rigid,
)
from gevbev_core.errors import CpmDecodeError
from gevbev_core.model.heads.keypoints import Keypoints
from gevbev_ros.bridge.arrays import from_seq, to_seq
from gevbev_ros.bridge.evidential import grid_from_msg, grid_to_msg
from gevbev_ros.bridge.geometry import (
    header,
    matrix_from_pose,
    ns_from_time,
    pose_from_matrix,
    time_from_ns,
)
from gevbev_ros.bridge.msgtypes import sent_ns

Encoding = Literal["float32", "compact"]
LAYERS = ("road", "object")


def _pose(msg: Any, where: str) -> np.ndarray:
    try:
        t = matrix_from_pose(msg)
    except ValueError as exc:
        raise CpmDecodeError(f"{where}: {exc}") from exc
    if not np.isfinite(t).all():
        raise CpmDecodeError(f"{where}: non-finite pose")
    if not is_rigid(t):
        raise CpmDecodeError(f"{where}: not a rigid 4x4 transform")
    return t


def request_to_msg(request: CpmRequestData, frame_id: str) -> CpmRequest:
    msg = CpmRequest(
        header=header(request.stamp_ns, frame_id),
        ego_id=request.ego_id,
        seq=request.seq,
        ego_pose=pose_from_matrix(request.t_map_from_ego),
        grid=grid_to_msg(request.grid),
        u_threshold=float(request.u_threshold),
        strategy=int(request.strategy),
        mask_encoding=CpmRequest.MASK_ZLIB,
        recipients=list(request.recipients),
        stage_two=bool(request.stage_two),
        byte_budget=int(request.byte_budget),
    )
    if request.deadline_ns is not None:
        msg.deadline = time_from_ns(request.deadline_ns)
    for layer in LAYERS:
        mask = request.mask(layer)
        _, data = encode_request_mask(mask, MaskEncoding.ZLIB)
        setattr(msg, f"{layer}_mask", to_seq(data, np.uint8))
        setattr(msg, f"{layer}_count", int(mask.sum()))
    return msg


def request_from_msg(msg: Any) -> CpmRequestData:
    """CpmRequestData of a message; CpmDecodeError naming the field for anything inconsistent."""
    grid = grid_from_msg(msg.grid, "CpmRequest.grid")
    masks = {}
    for layer in LAYERS:
        data = bytes(from_seq(getattr(msg, f"{layer}_mask"), np.uint8))
        mask = decode_request_mask(data, grid.num_cells, int(msg.mask_encoding))
        count = int(getattr(msg, f"{layer}_count"))
        if int(mask.sum()) != count:
            raise CpmDecodeError(
                f"CpmRequest.{layer}_mask has {int(mask.sum())} cells, {layer}_count says {count}"
            )
        masks[layer] = mask
    if int(msg.strategy) not in (s.value for s in Strategy):
        raise CpmDecodeError(f"CpmRequest.strategy {msg.strategy} is unknown")
    u = float(msg.u_threshold)
    if not 0.0 <= u <= 1.0:
        raise CpmDecodeError(f"CpmRequest.u_threshold {u} not in [0, 1]")
    deadline = ns_from_time(msg.deadline)
    return CpmRequestData(
        ego_id=msg.ego_id,
        seq=int(msg.seq),
        stamp_ns=ns_from_time(msg.header.stamp),
        t_map_from_ego=_pose(msg.ego_pose, "CpmRequest.ego_pose"),
        grid=grid,
        u_threshold=u,
        strategy=Strategy(int(msg.strategy)),
        road_mask=masks["road"],
        object_mask=masks["object"],
        deadline_ns=deadline if deadline > 0 else None,
        stage_two=bool(msg.stage_two),
        recipients=tuple(str(r) for r in msg.recipients),
        byte_budget=int(msg.byte_budget),
    )


def cells_to_msg(
    layer: LayerEvidence, request_mask: np.ndarray, encoding: Encoding
) -> CellEvidence:
    if encoding == "float32":
        return CellEvidence(
            encoding=CellEvidence.ENCODING_FLOAT32,
            num_cells=len(layer),
            cell_index=to_seq(layer.cells, np.uint32),
            evidence=to_seq(layer.evidence.ravel(), np.float32),
        )
    data = encode_compact(request_mask, layer.cells, layer.evidence)
    return CellEvidence(
        encoding=CellEvidence.ENCODING_COMPACT,
        num_cells=len(layer),
        compact=to_seq(data, np.uint8),
    )


def cells_from_msg(msg: Any, request_mask: np.ndarray, where: str) -> LayerEvidence:
    if msg.encoding == CellEvidence.ENCODING_FLOAT32:
        cells = from_seq(msg.cell_index, np.uint32)
        evidence = from_seq(msg.evidence, np.float32)
        validate_float32(cells, evidence, num_grid_cells=request_mask.size)
        evidence = evidence.reshape(-1, 2)
    elif msg.encoding == CellEvidence.ENCODING_COMPACT:
        cells, evidence = decode_compact(bytes(from_seq(msg.compact, np.uint8)), request_mask)
    else:
        raise CpmDecodeError(f"{where}.encoding {msg.encoding} is unknown")
    if len(cells) != int(msg.num_cells):
        raise CpmDecodeError(f"{where}: {len(cells)} cells, num_cells says {msg.num_cells}")
    if len(cells) and not request_mask[cells].all():
        raise CpmDecodeError(f"{where}: answers cells that were not requested")
    return LayerEvidence(cells.astype(np.uint32), np.ascontiguousarray(evidence, np.float32))


class KeypointPacker:
    """COMPACT payloads of the last few keypoint sets, each encoded once (one frame's
    keypoints answer several requests): pack() before the first request keeps the encoding
    off the answer path."""

    def __init__(self, size: int = 4) -> None:
        self.size = size
        self._packed: OrderedDict[int, tuple[Keypoints, bytes]] = OrderedDict()

    def pack(self, kp: Keypoints) -> bytes:
        """encode_keypoints(kp), cached by identity; ValueError if kp cannot be encoded."""
        hit = self._packed.get(id(kp))
        if hit is not None and hit[0] is kp:
            return hit[1]
        data = encode_keypoints(kp)
        self._packed[id(kp)] = (kp, data)
        while len(self._packed) > self.size:
            self._packed.popitem(last=False)
        return data


def response_to_msg(
    response: CpmResponseData,
    request: CpmRequestData,
    frame_id: str,
    *,
    encoding: Encoding = "compact",
    keypoint_encoding: Encoding = "compact",
    packer: KeypointPacker | None = None,
) -> CpmResponse:
    """CpmResponse of `response` with its share (proposals; keypoints when present), all in
    the sender's frame; cell evidence in `encoding`, keypoints in `keypoint_encoding`
    (COMPACT through `packer` when given). ValueError if COMPACT keypoints cannot be encoded."""
    msg = CpmResponse(
        header=header(response.stamp_ns, frame_id),
        sender_id=response.sender_id,
        ego_id=response.ego_id,
        request_seq=response.request_seq,
        sender_pose=pose_from_matrix(response.t_map_from_sender),
        u_coop=float(response.u_coop),
        road=cells_to_msg(response.road, request.road_mask, encoding),
        object=cells_to_msg(response.object, request.object_mask, encoding),
        road_omitted=int(response.omitted.road),
        object_omitted=int(response.omitted.object),
        keypoints_omitted=bool(response.omitted.keypoints),
    )
    share = response.share
    if share is None:
        return msg
    msg.proposal_centers = to_seq(share.boxes[:, :3].ravel(), np.float32)
    msg.proposal_sizes = to_seq(share.boxes[:, 3:6].ravel(), np.float32)
    msg.proposal_yaws = to_seq(share.boxes[:, 6], np.float32)
    msg.proposal_scores = to_seq(share.scores, np.float32)
    kp = share.keypoints
    if kp is None:
        return msg
    msg.keypoint_feature_dim = kp.channels
    if keypoint_encoding == "compact":
        packed = packer.pack(kp) if packer is not None else encode_keypoints(kp)
        msg.keypoint_encoding = CpmResponse.KEYPOINTS_COMPACT
        msg.keypoint_packed = to_seq(np.frombuffer(packed, np.uint8), np.uint8)
    else:
        msg.keypoint_encoding = CpmResponse.KEYPOINTS_FLOAT32
        msg.keypoint_xyz = to_seq(kp.xyz.ravel(), np.float32)
        msg.keypoint_features = to_seq(kp.features.ravel(), np.float32)
    return msg


def response_from_msg(
    msg: Any, request: CpmRequestData, *, keypoint_channels: int | None = None
) -> CpmResponseData:
    """CpmResponseData of a response to `request` with its share; CpmDecodeError if the
    response does not fit the request. A share part that cannot be read (proposals, or
    keypoints of another width than keypoint_channels) is left out and named in
    share.problems as "proposals: ..." / "keypoints: ..."."""
    if msg.ego_id != request.ego_id or int(msg.request_seq) != request.seq:
        raise CpmDecodeError(
            f"CpmResponse from {msg.sender_id!r} answers {msg.ego_id!r}/{msg.request_seq}, "
            f"not the request {request.ego_id!r}/{request.seq}"
        )
    u = float(msg.u_coop)
    if not 0.0 < u <= 1.0:
        raise CpmDecodeError(f"CpmResponse.u_coop {u} not in (0, 1]")
    return CpmResponseData(
        sender_id=msg.sender_id,
        ego_id=msg.ego_id,
        request_seq=int(msg.request_seq),
        stamp_ns=ns_from_time(msg.header.stamp),
        t_map_from_sender=_pose(msg.sender_pose, "CpmResponse.sender_pose"),
        u_coop=u,
        road=cells_from_msg(msg.road, request.road_mask, "CpmResponse.road"),
        object=cells_from_msg(msg.object, request.object_mask, "CpmResponse.object"),
        share=share_from_msg(msg, keypoint_channels),
        omitted=Omitted(
            int(msg.road_omitted), int(msg.object_omitted), bool(msg.keypoints_omitted)
        ),
    )


def decode_response(
    msg: Any, request: CpmRequestData | None, *, keypoint_channels: int | None = None
) -> tuple[CpmResponseData | None, str]:
    """(response, "") of a response to `request`, or (None, why) when it cannot be decoded
    or does not fit; (None, "") without the request (unknown or already closed)."""
    if request is None:
        return None, ""
    try:
        return response_from_msg(msg, request, keypoint_channels=keypoint_channels), ""
    except (CpmDecodeError, ValueError) as exc:
        return None, str(exc)


def arrival_from_msg(
    msg: Any,
    request: CpmRequestData | None,
    received: int,
    arrival_ns: int,
    info: dict[str, int] | None,
    *,
    keypoint_channels: int | None = None,
) -> Arrival:
    """The Arrival of CpmResponse `msg` (received as `received` bytes at `arrival_ns`, DDS
    message info `info`) for `request` (None: unknown or closed, not decoded): decoded once,
    here; its wire size; when the sender published it (info's source timestamp)."""
    response, problem = decode_response(msg, request, keypoint_channels=keypoint_channels)
    size = wire_size(msg, received)
    return Arrival(msg.sender_id, arrival_ns, response, size, problem, sent_ns(info))


def share_from_msg(msg: Any, keypoint_channels: int | None = None) -> StageTwoShare:
    """The stage-two share of a CpmResponse (sender frame); unreadable parts left out and
    named in problems."""
    problems = []
    try:
        boxes, scores = proposals_from_msg(msg)
    except CpmDecodeError as exc:
        boxes, scores = np.zeros((0, 7)), np.zeros(0)
        problems.append(f"proposals: {exc}")
    kp = None
    if len(msg.keypoint_xyz) or len(msg.keypoint_packed):
        try:
            xyz, feats = keypoints_from_msg(msg, channels=keypoint_channels)
            kp = Keypoints(xyz, feats, msg.header.frame_id)
        except (CpmDecodeError, ValueError) as exc:
            problems.append(f"keypoints: {exc}")
    return StageTwoShare(boxes, scores.astype(np.float64), kp, tuple(problems))


def proposals_from_msg(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    """(boxes float64[P, 7], scores float32[P]) in the sender's frame; CpmDecodeError if the
    arrays disagree."""
    yaws = from_seq(msg.proposal_yaws, np.float32)
    p = yaws.size
    centers = from_seq(msg.proposal_centers, np.float32)
    sizes = from_seq(msg.proposal_sizes, np.float32)
    scores = from_seq(msg.proposal_scores, np.float32)
    if centers.size != 3 * p or sizes.size != 3 * p or scores.size != p:
        raise CpmDecodeError("CpmResponse proposals: array lengths disagree")
    boxes = np.concatenate([centers.reshape(p, 3), sizes.reshape(p, 3), yaws[:, None]], axis=1)
    if not np.isfinite(boxes).all() or not np.isfinite(scores).all():
        raise CpmDecodeError("CpmResponse proposals: non-finite values")
    return boxes.astype(np.float64), scores.copy()


def keypoints_from_msg(msg: Any, *, channels: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(xyz float32[Q, 3], features float32[Q, C]) of either encoding; CpmDecodeError if the
    arrays or the COMPACT payload disagree with keypoint_feature_dim (or with `channels`, the
    width the reader needs, checked before decoding) or are not finite."""
    c = int(msg.keypoint_feature_dim)
    if channels is not None and c != channels:
        raise CpmDecodeError(
            f"CpmResponse keypoints: feature_dim {c}, the reader needs {channels}"
        )
    if int(msg.keypoint_encoding) == CpmResponse.KEYPOINTS_COMPACT:
        if len(msg.keypoint_xyz) or len(msg.keypoint_features):
            raise CpmDecodeError("CpmResponse keypoints: COMPACT with float32 arrays too")
        packed = bytes(from_seq(msg.keypoint_packed, np.uint8))
        kp = decode_keypoints(packed, "sender", channels=c)
        return kp.xyz, kp.features
    if int(msg.keypoint_encoding) != CpmResponse.KEYPOINTS_FLOAT32 or len(msg.keypoint_packed):
        raise CpmDecodeError(
            f"CpmResponse keypoints: unknown keypoint_encoding {msg.keypoint_encoding} or a "
            "packed payload with float32 keypoints"
        )
    xyz = from_seq(msg.keypoint_xyz, np.float32)
    feats = from_seq(msg.keypoint_features, np.float32)
    q = xyz.size // 3
    if xyz.size % 3 or feats.size != q * c:
        raise CpmDecodeError(
            f"CpmResponse keypoints: {xyz.size} coordinates, {feats.size} feature values, "
            f"feature_dim {c}"
        )
    if not (np.isfinite(xyz).all() and np.isfinite(feats).all()):
        raise CpmDecodeError("CpmResponse keypoints: non-finite values")
    return xyz.reshape(q, 3).copy(), feats.reshape(q, c).copy()


def stage_two_bytes(msg: Any) -> int:
    """CDR bytes of a CpmResponse's proposal and keypoint fields: per array a 4-byte length
    and its values (4 bytes per float32, 1 per packed byte), plus keypoint_feature_dim and
    keypoint_encoding (alignment padding between fields, at most 3 bytes each, is not
    counted); equal to gevbev_core's stage_two_bytes of the same content."""
    floats = sum(4 + 4 * len(getattr(msg, name)) for name in _STAGE_TWO_ARRAYS)
    return 3 + floats + 4 + len(msg.keypoint_packed)


_STAGE_TWO_ARRAYS = (
    "proposal_centers",
    "proposal_sizes",
    "proposal_yaws",
    "proposal_scores",
    "keypoint_xyz",
    "keypoint_features",
)


def wire_size(msg: Any, received: int) -> WireSize:
    """WireSize of a CpmResponse received as `received` bytes: its layers' and its security
    block's standalone CDR size (without the 4-byte encapsulation header) and its stage-two
    part."""
    from rclpy.serialization import serialize_message

    return WireSize(
        total=received,
        road=len(serialize_message(msg.road)) - 4,
        object=len(serialize_message(msg.object)) - 4,
        stage_two=stage_two_bytes(msg),
        security=len(serialize_message(msg.security)) - 4,
    )
