"""Child process of test_flood: floods a topic with pre-serialized CPM bytes at a fixed rate.

Usage: flooder.py KIND RATE_HZ SECONDS REPORT_JSON EGO_ID VICTIM_ID
KIND    unsigned   requests of a stranger (ego id 999), valid content, no signature
        forged     requests under EGO_ID signed with vehicle 666's valid key, then one body
                   byte changed: each costs the receiver an ECDSA verify (bad_signature)
        garbage    random bytes on the request topic (undecodable)
        oversize   2 MiB requests (over the 1 MiB limit), at RATE_HZ (keep it low)
        response   1 MiB responses under VICTIM_ID to EGO_ID, unsigned, on its response topic
Every message is serialized before the flood starts and published as raw bytes; the rate is
held by a schedule (no drift). The flood starts once the topic has a subscriber and lasts
SECONDS, then the process idles until stopped. The report (written when the flood ends):
{"sent", "seconds", "rate_hz", "start", "end"} (times: time.time()).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np


def pool(kind: str, ego: str, victim: str) -> tuple[str, type, list[bytes]]:
    from gevbev_msgs.msg import CellEvidence, CpmRequest, CpmResponse

    from gevbev_core.cpm.select import CpmRequestData, Strategy
    from gevbev_core.data.types import GridSpec
    from gevbev_core.trust import Gate, SecurityMode, Signer, Verifier, load_ca, load_identity
    from gevbev_ros.bridge.arrays import to_seq
    from gevbev_ros.bridge.cpm import request_to_msg
    from gevbev_ros.bridge.security import sign_to_wire
    from gevbev_ros.bridge.wire import wire_bytes

    rng = np.random.default_rng(abs(hash(kind)) % 2**32)
    grid = GridSpec.centered(50.0, 0.4)
    if kind == "garbage":
        return (
            "/cpm/request",
            CpmRequest,
            [rng.bytes(int(rng.integers(8, 3000))) for _ in range(500)],
        )
    if kind == "response":
        cells = np.arange(0, 2 * 87_000, 2, dtype=np.uint32)  # ~1 MiB of FLOAT32 evidence
        layer = CellEvidence(
            num_cells=len(cells),
            cell_index=to_seq(cells, np.uint32),
            evidence=to_seq(np.ones(2 * len(cells)), np.float32),
        )
        msg = CpmResponse(sender_id=victim, ego_id=ego, request_seq=1, u_coop=1.0, object=layer)
        msg.sender_pose.orientation.w = 1.0
        out = []
        for seq in range(20):
            msg.request_seq = seq
            out.append(wire_bytes(msg))
        return f"/cav_{victim}/cpm/response", CpmResponse, out
    mask = rng.random(grid.num_cells) < 0.3
    gate = Gate(SecurityMode.OFF)
    if kind == "forged":  # every message with the full certificate: nothing refused unread
        keys = Path(os.environ.get("GEVBEV_KEYS_DIR", ""))
        gate = Gate(
            SecurityMode.ENFORCE,
            Signer(load_identity(keys, "666"), certificate_period_s=0.0),
            Verifier(load_ca(keys)),
        )
    out = []
    for seq in range(1000 if kind != "oversize" else 5):
        data = CpmRequestData("666" if kind == "forged" else "999", 10**6 + seq, time.time_ns(),
                              np.eye(4), grid, 0.5, Strategy.ALL, mask, mask)  # fmt: skip
        msg = request_to_msg(data, "cav_999/lidar")
        if kind == "oversize":
            msg.recipients = ["x" * 1000] * 2100
        raw = bytearray(sign_to_wire(msg, gate))
        if kind == "forged":
            raw[40] ^= 0x01  # in the body: the signature no longer matches
        out.append(bytes(raw))
    return "/cpm/request", CpmRequest, out


def main() -> int:
    kind, rate, duration = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
    report = Path(sys.argv[4])
    ego, victim = sys.argv[5], sys.argv[6]
    from gevbev_ros.rosenv import apply_ros_environment

    apply_ros_environment()
    import rclpy

    from gevbev_ros.bridge.msgtypes import cpm_qos

    topic, cls, messages = pool(kind, ego, victim)
    rclpy.init(args=[])
    node = rclpy.create_node(f"flooder_{kind}")
    pub = node.create_publisher(cls, topic, cpm_qos(depth=10))
    print(
        f"flooder {kind}: ready, {len(messages)} messages of {len(messages[0])} bytes", flush=True
    )
    sent, period = 0, 1.0 / rate
    try:
        while rclpy.ok() and not pub.get_subscription_count():
            time.sleep(0.05)
        started, wall = time.monotonic(), time.time()
        next_t = started
        while rclpy.ok() and next_t - started < duration:
            pub.publish(messages[sent % len(messages)])
            sent += 1
            next_t += period
            pause = next_t - time.monotonic()
            if pause > 0:
                time.sleep(pause)
        seconds = time.monotonic() - started
        summary = {"sent": sent, "seconds": seconds, "rate_hz": sent / seconds,
                   "start": wall, "end": wall + seconds}  # fmt: skip
        report.write_text(json.dumps(summary))
        while rclpy.ok():
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    except Exception:  # publishing after the context went down (SIGINT)
        if rclpy.ok():
            raise
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
