"""CPM QoS (lifespan = deadline, small KEEP_LAST, reliable or best-effort) and arrival times."""

from __future__ import annotations

import pytest
from rclpy.qos import HistoryPolicy, ReliabilityPolicy

from gevbev_ros.bridge.msgtypes import cpm_qos, received_ns, sent_ns


def test_cpm_qos_has_the_deadline_as_lifespan_and_a_small_depth() -> None:
    q = cpm_qos("reliable", 100.0)
    assert q.reliability == ReliabilityPolicy.RELIABLE and q.history == HistoryPolicy.KEEP_LAST
    assert q.depth <= 5 and q.lifespan.nanoseconds == 100_000_000
    b = cpm_qos("best_effort", 0.0)
    assert b.reliability == ReliabilityPolicy.BEST_EFFORT
    assert b.lifespan.nanoseconds <= 0 or b.lifespan.nanoseconds > 10**15  # unlimited
    with pytest.raises(ValueError, match="best_effort"):
        cpm_qos("sometimes")


def test_arrival_is_the_received_timestamp_not_the_callback_time() -> None:
    info = {"source_timestamp": 1_000, "received_timestamp": 2_000}
    assert received_ns(info, 9_999) == 2_000
    assert received_ns({"received_timestamp": 0}, 9_999) == 9_999
    assert received_ns(None, 7) == 7
    assert sent_ns(info) == 1_000 and sent_ns({}) == 0 and sent_ns(None) == 0
