"""Cooperative perception: CPM request/response selection, wire encodings, evidence fusion."""

from gevbev_core.cpm.accounting import LayerBytes, request_bytes, response_bytes
from gevbev_core.cpm.encoding import (
    MaskEncoding,
    compact_roundtrip,
    decode_compact,
    decode_float32,
    decode_request_mask,
    encode_compact,
    encode_float32,
    encode_request_mask,
    paper_bytes,
    validate_float32,
)
from gevbev_core.cpm.fusion import (
    FusionResult,
    GridEvidence,
    fuse,
    share_all_request,
)
from gevbev_core.cpm.select import (
    CpmRequestData,
    CpmResponseData,
    LayerEvidence,
    Strategy,
    make_request,
    make_response,
    road_cells_in_frame,
)

__all__ = [
    "CpmRequestData",
    "CpmResponseData",
    "FusionResult",
    "GridEvidence",
    "LayerBytes",
    "LayerEvidence",
    "MaskEncoding",
    "Strategy",
    "compact_roundtrip",
    "decode_compact",
    "decode_float32",
    "decode_request_mask",
    "encode_compact",
    "encode_float32",
    "encode_request_mask",
    "fuse",
    "make_request",
    "make_response",
    "paper_bytes",
    "request_bytes",
    "response_bytes",
    "road_cells_in_frame",
    "share_all_request",
    "validate_float32",
]
