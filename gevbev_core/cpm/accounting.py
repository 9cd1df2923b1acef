"""Exact CPM byte counts per response and layer: the paper's count, FLOAT32 and COMPACT."""

from __future__ import annotations

from dataclasses import dataclass

from gevbev_core.cpm.encoding import (
    encode_compact,
    encode_float32,
    encode_request_mask,
    paper_bytes,
)
from gevbev_core.cpm.select import CpmRequestData, CpmResponseData

__all__ = ["LayerBytes", "request_bytes", "response_bytes"]


@dataclass(frozen=True)
class LayerBytes:
    """Bytes of one layer of one response: num_cells answered; paper = 8 per cell (no
    positions); float32 = len(encode_float32); compact = len(encode_compact)."""

    num_cells: int
    paper: int
    float32: int
    compact: int

    def __add__(self, other: LayerBytes) -> LayerBytes:
        return LayerBytes(
            self.num_cells + other.num_cells,
            self.paper + other.paper,
            self.float32 + other.float32,
            self.compact + other.compact,
        )


def response_bytes(request: CpmRequestData, response: CpmResponseData) -> dict[str, LayerBytes]:
    """{"road": LayerBytes, "object": LayerBytes} of the cell evidence of `response`.

    Counts the encoded byte strings exactly (headers and cell positions included); the ROS
    message adds its own fixed fields (ids, pose, sequence lengths) on top.
    """
    out = {}
    for name in ("road", "object"):
        layer = response.layer(name)
        out[name] = LayerBytes(
            num_cells=len(layer),
            paper=paper_bytes(len(layer)),
            float32=len(encode_float32(layer.cells, layer.evidence)),
            compact=len(encode_compact(request.mask(name), layer.cells, layer.evidence)),
        )
    return out


def request_bytes(request: CpmRequestData) -> dict[str, int]:
    """{"road": n, "object": n}: bytes of each request mask in its smaller encoding."""
    return {
        name: len(encode_request_mask(request.mask(name), None)[1]) for name in ("road", "object")
    }
