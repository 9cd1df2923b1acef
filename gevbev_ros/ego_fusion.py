"""The ego's fusion worker: closed requests are fused off the executor thread and published.

ego_node's executor decides when a request closes (every expected CAV answered, or its
deadline's Alarm); EgoFusion fuses it on its own thread (EgoSession.close: the evidential
fusion and, with adaptive budgets, what the budget learns), publishes the fused map at once,
then the late-fused boxes refined by stage two (BoxFusion, with the ego's own proposals and
keypoints, which may trail the answers: OWN_SHARE_WAIT_S), the problems as logs, the counts
and FusionStats. A failure is counted and logged; the worker goes on.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from gevbev_core.cooperative import BoxFusion, EgoSession, OwnShares
from gevbev_ros.outputs import EgoOutputs
from gevbev_ros.params import Counters

__all__ = ["OWN_SHARE_WAIT_S", "EgoFusion"]

#: how long late box fusion waits for the ego's own proposals, which come on their own topic
#: and may trail the answers (seconds)
OWN_SHARE_WAIT_S = 0.1


class EgoFusion:
    """Fuses and publishes the requests submitted to it, one at a time, on its thread.
    now_ns: the node's clock; rejected(): CPMs the security gate refused so far. The ego's
    keypoints are expected when `boxes` has stage two's refiner."""

    def __init__(
        self, session: EgoSession, out: EgoOutputs, boxes: BoxFusion, own: OwnShares, *,
        counters: Counters, log: Any, now_ns: Callable[[], int], rejected: Callable[[], int],
    ) -> None:  # fmt: skip
        self.session, self.out, self.boxes, self.own = session, out, boxes, own
        self.counters, self.log, self.now_ns, self.rejected = counters, log, now_ns, rejected
        self.latencies_ms: list[float] = []  # request published -> fused map published
        self._worker = ThreadPoolExecutor(1, thread_name_prefix="fusion")

    def submit(self, pending: Any, closed_ns: int) -> None:
        """Fuse closed request `pending` (closed at closed_ns) on the worker."""
        self._worker.submit(self._finish, pending, closed_ns)

    def median_latency_ms(self, last: int = 200) -> float:
        lat = self.latencies_ms[-last:]
        return float(np.median(lat)) if lat else float("nan")

    def close(self) -> None:
        """Finish what was submitted."""
        self._worker.shutdown(wait=True, cancel_futures=False)

    def _finish(self, pending: Any, closed_ns: int) -> None:
        try:
            self._fuse(pending, closed_ns)
        except Exception as exc:
            self.counters.add("failed_fusions")
            self.log.error(f"fusion of request {pending.request.seq}: {exc}")

    def _fuse(self, pending: Any, closed_ns: int) -> None:
        out, cpu_bound = self.session.close(pending, closed_ns)
        primary = pending.mode == self.session.primary
        self.out.publish_map(out.result, pending, primary)
        latency_ms = (self.now_ns() - pending.opened_ns) / 1e6
        # the fused map is out: boxes, logs and stats do not delay it
        self.counters.add("budget_cpu_bound", int(cpu_bound))
        boxes = self._boxes(out) if primary else None
        for line in out.problems:
            self.log.warning(line)
        for name, n in out.counts().items():
            self.counters.add(name, n)
        self.latencies_ms.append(latency_ms)
        self.out.publish_stats(out, boxes, latency_ms, self.rejected())

    def _boxes(self, out: Any) -> Any:
        """Late-fused boxes of the ego's own share and the fused answers' shares, refined by
        stage two, published; the FusedBoxes, or None (nothing to fuse, or it failed:
        counted)."""
        stamp = out.pending.request.stamp_ns
        own = self.own.share(stamp, wait_s=OWN_SHARE_WAIT_S)  # the map is out already
        if self.boxes.refine is not None and not self.own.has_keypoints(stamp):
            self.counters.add("ego_keypoints_missing")
        try:  # the boxes are their own output: a failure here keeps the stats
            fused = self.boxes.of(out, own)
        except Exception as exc:
            self.counters.add("failed_box_fusions")
            self.log.error(f"boxes of request {out.pending.request.seq}: {exc}")
            return None
        if fused is not None:
            for line in fused.problems:
                self.counters.add("bad_keypoints")
                self.log.error(line)
            self.out.publish_boxes(fused, stamp)
        return fused
