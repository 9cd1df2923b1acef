"""gevbev_core stays pure: importing all of it pulls in no ROS, message or bag package."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

CORE = Path(__file__).resolve().parents[2] / "gevbev_core"
FORBIDDEN = ("rclpy", "rosbags", "mcap", "mcap_ros2", "rosidl", "ament_index_python", "rcl_")
MSG_SUFFIXES = ("_msgs", "_srvs", "_interfaces")


def test_gevbev_core_imports_no_ros_or_bag_package() -> None:
    modules = sorted(
        ".".join(p.relative_to(CORE.parent).with_suffix("").parts).removesuffix(".__init__")
        for p in CORE.rglob("*.py")
    )
    assert "gevbev_core.data.types" in modules
    code = (
        "import importlib, json, sys\n"
        f"for m in {modules!r}: importlib.import_module(m)\n"
        "print(json.dumps(sorted(sys.modules)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    loaded = json.loads(out.stdout)
    bad = [
        m
        for m in loaded
        if m.split(".")[0].startswith(FORBIDDEN) or m.split(".")[0].endswith(MSG_SUFFIXES)
    ]
    assert not bad, f"gevbev_core pulled in ROS/bag modules: {bad}"
