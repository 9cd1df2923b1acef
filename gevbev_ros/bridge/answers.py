"""A cav_node's CPM answers on the wire: CpmResponseData -> the signed bytes it publishes."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, cast, get_args

from gevbev_core.cpm.select import CpmRequestData, CpmResponseData
from gevbev_core.trust import Gate
from gevbev_ros.bridge.cpm import Encoding, KeypointPacker, response_to_msg
from gevbev_ros.bridge.security import block_bound, sign_to_wire
from gevbev_ros.bridge.wire import wire_bytes

if TYPE_CHECKING:
    from gevbev_core.model.heads.keypoints import Keypoints

__all__ = ["ResponseEncoder"]


def _encoding(name: str) -> Encoding:
    if name not in get_args(Encoding):
        raise ValueError(f"encoding {name!r}: use one of {', '.join(get_args(Encoding))}")
    return cast(Encoding, name)


class ResponseEncoder:
    """Responses of one sender (its sensor frame `frame_id`) in the cell `encoding` and
    `keypoint_encoding` (both may change between answers: live parameters), signed by `gate`.
    COMPACT keypoints are encoded once per frame (prepare) and reused by every answer."""

    def __init__(self, frame_id: str, gate: Gate, encoding: str, keypoint_encoding: str) -> None:
        self.frame_id, self.gate = frame_id, gate
        self.encoding, self.keypoint_encoding = _encoding(encoding), _encoding(keypoint_encoding)
        self.packer = KeypointPacker()
        self.security_bound = block_bound(gate)

    def prepare(self, keypoints: Keypoints) -> None:
        """Encode a frame's keypoints now, off the answer path (COMPACT only); ValueError if
        they cannot be encoded (the frame then answers without stage two)."""
        if self.keypoint_encoding == "compact":
            self.packer.pack(keypoints)

    def message(self, request: CpmRequestData, response: CpmResponseData) -> Any:
        """The CpmResponse, its security block empty."""
        return response_to_msg(
            response, request, self.frame_id, encoding=self.encoding,
            keypoint_encoding=self.keypoint_encoding, packer=self.packer,
        )  # fmt: skip

    def size(self, request: CpmRequestData, response: CpmResponseData) -> int:
        """Wire bytes of the response as wire() sends it (for byte budgets): exact, plus at
        most the security block's (its full-certificate form) when signing."""
        return len(wire_bytes(self.message(request, response))) + self.security_bound

    def wire(self, request: CpmRequestData, response: CpmResponseData) -> bytes:
        """The bytes to publish: the message signed over its exact serialization."""
        return sign_to_wire(self.message(request, response), self.gate)
