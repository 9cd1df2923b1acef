"""Cost of signed CPMs per message: signing and verifying against plain (de)serialization.

Messages of the demo's size: a CPM_all request over the 250 x 250 grid and a response with
COMPACT evidence for 2,000 road and 800 object cells, 30 proposals and 3,000 COMPACT
keypoints of 32 features. Per message, medians over interleaved repetitions:
  send    wire_bytes(msg) (serialize, the reference) vs sign_to_wire(msg, gate) (serialize
          once, walk the CDR, ECDSA sign, append the SecurityBlock)
  receive deserialize_message (the reference) vs read_signed + Verifier.check (the CDR walk,
          the freshness / replay / certificate checks, ECDSA verify) before deserializing
and the SecurityBlock's bytes (certificate once a second, its digest otherwise).
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
RUNS = 300


def _messages() -> tuple[Any, Any, Any]:
    from gevbev_core.cpm.select import (
        CpmRequestData,
        CpmResponseData,
        LayerEvidence,
        StageTwoShare,
        Strategy,
    )
    from gevbev_core.data.types import GridSpec
    from gevbev_core.model.heads.keypoints import Keypoints
    from gevbev_ros.bridge.cpm import request_to_msg, response_to_msg

    rng = np.random.default_rng(0)
    grid = GridSpec.centered(50.0, 0.4)
    road, obj = rng.random(grid.num_cells) < 0.3, rng.random(grid.num_cells) < 0.15
    request = CpmRequestData("641", 7, 10**18, np.eye(4), grid, 0.5, Strategy.ALL, road, obj,
                             deadline_ns=10**18 + 5 * 10**7, stage_two=True)  # fmt: skip

    def layer(mask: np.ndarray, n: int) -> LayerEvidence:
        cells = np.sort(rng.choice(np.flatnonzero(mask), n, replace=False)).astype(np.uint32)
        return LayerEvidence(cells, rng.uniform(0, 20, (n, 2)).astype(np.float32))

    boxes = np.concatenate([rng.uniform(-40, 40, (30, 3)), rng.uniform(1, 5, (30, 3)),
                            rng.uniform(-3, 3, (30, 1))], axis=1)  # fmt: skip
    kp = Keypoints(rng.uniform(-40, 40, (3000, 3)).astype(np.float32),
                   rng.normal(0, 1, (3000, 32)).astype(np.float32), "cav_650/lidar")  # fmt: skip
    share = StageTwoShare(boxes, rng.uniform(0, 1, 30), kp)
    response = CpmResponseData("650", "641", 7, 10**18, np.eye(4), 1.0, layer(road, 2000),
                               layer(obj, 800), share)  # fmt: skip
    return (request_to_msg(request, "cav_641/lidar"),
            response_to_msg(response, request, "cav_650/lidar"), request)  # fmt: skip


def _median_us(fns: dict[str, Callable[[], object]]) -> dict[str, float]:
    """Median time (us) of each function, the functions interleaved run by run."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(RUNS):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[name].append(1e6 * (time.perf_counter() - t))
    return {k: statistics.median(v) for k, v in times.items()}


def main() -> int:
    sys.path.insert(0, str(REPO))
    from rclpy.serialization import deserialize_message

    from gevbev_core.trust import Gate, TrustPolicy, Verifier, init_ca, issue, load_ca
    from gevbev_core.trust.ecdsa import sign, verify
    from gevbev_ros.bridge.security import read_signed, sign_to_wire
    from gevbev_ros.bridge.wire import wire_bytes

    request_msg, response_msg, _ = _messages()
    rows: list[dict[str, object]] = []
    with tempfile.TemporaryDirectory() as tmp:
        store = Path(tmp) / "keys"
        init_ca(store)
        for vid in ("641", "650"):
            issue(store, vid)
        ca = load_ca(store)
        for name, msg, vid in (("CpmRequest", request_msg, "641"),
                               ("CpmResponse", response_msg, "650")):  # fmt: skip
            gate = Gate.open("enforce", store, vid)
            first = sign_to_wire(msg, gate)  # carries the certificate
            later = sign_to_wire(msg, gate)  # within the second: the digest only
            cls = type(msg)
            # a verifier that knows the certificate; each check a fresh replay key
            verifier = Verifier(ca, TrustPolicy(rate_hz=1e9, verify_budget_hz=1e9))
            head = read_signed(first, cls)
            verifier.check(head.sender_id, ("warm",), head.body, head.security)
            keys = iter(range(10**9))

            def check(raw: bytes = later, cls: Any = cls, v: Verifier = verifier,
                      keys: Any = keys) -> None:  # fmt: skip
                h = read_signed(raw, cls)
                assert v.check(h.sender_id, next(keys), h.body, h.security) is None

            body = read_signed(later, cls).body
            key = gate.signer.identity.key if gate.signer else None
            assert key is not None
            signature = sign(key, body)
            point = gate.signer.identity.certificate.public_key if gate.signer else b""
            t = _median_us(
                {
                    "serialize": partial(wire_bytes, msg),
                    "sign_to_wire": partial(sign_to_wire, msg, gate),
                    "deserialize": partial(deserialize_message, later, cls),
                    "read_signed+check": check,
                    "ecdsa_sign": partial(sign, key, body),
                    "ecdsa_verify": partial(verify, point, body, signature),
                }
            )
            rows.append(
                {
                    "message": name,
                    "bytes": len(later),
                    "security_B_digest": read_signed(later, cls).security_bytes,
                    "security_B_certificate": read_signed(first, cls).security_bytes,
                    "serialize_us": round(t["serialize"], 1),
                    "sign_to_wire_us": round(t["sign_to_wire"], 1),
                    "send_ratio": round(t["sign_to_wire"] / t["serialize"], 2),
                    "deserialize_us": round(t["deserialize"], 1),
                    "verify_path_us": round(t["read_signed+check"], 1),
                    "receive_ratio": round(t["read_signed+check"] / t["deserialize"], 2),
                    "ecdsa_sign_us": round(t["ecdsa_sign"], 1),
                    "ecdsa_verify_us": round(t["ecdsa_verify"], 1),
                }
            )
    print(json.dumps(rows, indent=1))
    from benchmarks.record import write_record

    notes = (
        f"Medians of {RUNS} interleaved runs, one process, one thread. send_ratio = "
        "sign_to_wire / serialize, receive_ratio = (read_signed + Verifier.check) / "
        "deserialize_message, both measured in the same run. The SecurityBlock carries the "
        "119-byte certificate at most once a second per sender, its 8-byte digest otherwise."
    )
    print(write_record("bench_security", "Signed CPMs: sign and verify per message", rows, notes))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
