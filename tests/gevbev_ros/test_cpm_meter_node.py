"""cpm_meter as a process: it says when its reader matched a writer (what run_demo waits for),
and a message published right after that line is counted."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import pytest


@pytest.mark.ros
def test_the_meter_reports_the_match_and_counts_the_first_message_after_it(
    node, spawn, tmp_path: Path
) -> None:
    from std_msgs.msg import String

    pub = node.create_publisher(String, "/metered", 10)  # reliable, volatile
    out = tmp_path / "meter.json"
    meter = spawn(  # --duration: ends (and the wait below fails) if no match is ever reported
        "-m", "gevbev_ros.nodes.cpm_meter", "--topics", "/metered", "--json", str(out),
        "--duration", "30",
    )  # fmt: skip
    lines: list[str] = []
    while not any(x.startswith("cpm_meter: matched /metered (1 publishers)") for x in lines):
        line = meter.stdout.readline()
        assert line, "the meter ended before it matched the publisher:\n" + "".join(lines)
        lines.append(line)
    assert any(x.startswith("cpm_meter: subscribed /metered") for x in lines), lines
    pub.publish(String(data="first"))  # at once: volatile, lost if written before the match
    time.sleep(1.0)  # a reliable sample on loopback arrives within milliseconds
    meter.send_signal(signal.SIGINT)
    rest, _ = meter.communicate(timeout=30)
    assert meter.returncode == 0, rest
    records = json.loads(out.read_text())["messages"]
    assert [r["topic"] for r in records] == ["/metered"], rest
