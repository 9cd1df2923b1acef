"""Child process of test_trust: a stranger on the demo's DDS domain.

Usage: attacker.py spoof|replay VICTIM_ID REPORT_JSON
spoof:  listens for CPM requests and answers each at once under the cooperative CAV VICTIM's
        id with forged, plausible-looking object evidence (every requested object cell,
        e_fg 50, as if the sender stood at the ego), signed with its own valid fleet key
        (vehicle 666 of $GEVBEV_KEYS_DIR) when there is one, else unsigned.
replay: captures VICTIM's responses and publishes each again, byte for byte, at once.
The report lists what was sent: [[request seq, bytes, object cells], ...] (rewritten after
each message, so it is complete whenever the demo stops us).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np

from gevbev_ros.spin import run_node


class Attacker:
    def __init__(self, node: Any, mode: str, victim: str, report: Path) -> None:
        from gevbev_msgs.msg import CpmRequest, CpmResponse

        from gevbev_core.trust import Gate
        from gevbev_ros.bridge.msgtypes import cpm_qos
        from gevbev_ros.bridge.security import REQUEST_DEPTH

        self.node, self.mode, self.victim, self.report = node, mode, victim, report
        self.sent: list[list[int]] = []
        keys = os.environ.get("GEVBEV_KEYS_DIR", "")
        has_key = keys and (Path(keys) / "vehicles" / "666.cert").is_file()
        self.gate = Gate.open("enforce" if has_key else "off", keys, "666")
        topic, qos = f"/cav_{victim}/cpm/response", cpm_qos(depth=REQUEST_DEPTH)
        self.pub = node.create_publisher(CpmResponse, topic, qos)
        self.seen: set[bytes] = set()
        if mode == "spoof":
            node.create_subscription(CpmRequest, "/cpm/request", self.on_request, qos)
        else:
            node.create_subscription(CpmResponse, topic, self.on_response, qos, raw=True)
        self.write()

    def write(self) -> None:
        tmp = self.report.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.sent))
        tmp.replace(self.report)

    def on_request(self, msg: Any) -> None:
        from gevbev_msgs.msg import CellEvidence, CpmResponse

        from gevbev_ros.bridge.arrays import to_seq
        from gevbev_ros.bridge.cpm import request_from_msg
        from gevbev_ros.bridge.geometry import header
        from gevbev_ros.bridge.security import sign_to_wire

        request = request_from_msg(msg)
        cells = np.flatnonzero(request.object_mask).astype(np.uint32)
        evidence = np.zeros((len(cells), 2), np.float32)
        evidence[:, 0] = 50.0
        forged = CpmResponse(
            header=header(request.stamp_ns, f"cav_{self.victim}/lidar"),
            sender_id=self.victim,
            ego_id=request.ego_id,
            request_seq=request.seq,
            sender_pose=msg.ego_pose,
            u_coop=1.0,
            road=CellEvidence(encoding=CellEvidence.ENCODING_FLOAT32),
            object=CellEvidence(
                encoding=CellEvidence.ENCODING_FLOAT32,
                num_cells=len(cells),
                cell_index=to_seq(cells, np.uint32),
                evidence=to_seq(evidence.ravel(), np.float32),
            ),
        )
        data = sign_to_wire(forged, self.gate)
        self.pub.publish(data)
        self.sent.append([request.seq, len(data), len(cells)])
        self.write()

    def on_response(self, raw: bytes) -> None:
        digest = hashlib.sha256(raw).digest()
        if digest in self.seen:  # our own replay coming back
            return
        self.seen.add(digest)
        from gevbev_msgs.msg import CpmResponse

        from gevbev_ros.bridge.security import read_signed

        self.pub.publish(raw)
        seq = read_signed(raw, CpmResponse).key[1]
        self.sent.append([int(seq), len(raw), -1])  # type: ignore[call-overload]
        self.write()


def main() -> int:
    mode, victim, report = sys.argv[1], sys.argv[2], Path(sys.argv[3])
    build = lambda n: Attacker(n, mode, victim, report)  # noqa: E731
    return run_node(f"attacker_{mode}", build, sys.argv[:1])


if __name__ == "__main__":
    sys.exit(main())
