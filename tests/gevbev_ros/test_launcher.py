"""`ros2 run` compatibility: executables found through the ament index, wheel layout, CLI."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from gevbev_ros.launcher import ExecutableNotFoundError, resolve_executable
from gevbev_ros.rosenv import node_environment, ros_environment

REPO = Path(__file__).resolve().parents[2]


def test_resolves_executables_like_ros2_run() -> None:
    path = resolve_executable("gevbev_ros", "bag_play")
    assert path.parent.name == "gevbev_ros" and path.parent.parent.name == "lib"
    assert path.resolve() == (REPO / "scripts" / "bag_play").resolve()
    with pytest.raises(ExecutableNotFoundError, match=r"available: .*bag_play"):
        resolve_executable("gevbev_ros", "no_such_exe")
    with pytest.raises(ExecutableNotFoundError, match="not found in AMENT_PREFIX_PATH"):
        resolve_executable("no_such_package", "x")


def test_gevbev_run_execs_the_executable_with_the_ros_environment() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "gevbev_ros.cli", "run", "gevbev_ros", "bag_play", "--help"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "usage: bag_play" in done.stdout
    missing = subprocess.run(
        [sys.executable, "-m", "gevbev_ros.cli", "run", "nope"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert missing.returncode == 2 and "no executable 'nope'" in missing.stderr


def test_cli_help_lists_the_subcommands() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "gevbev_ros.cli", "--help"],
        capture_output=True,
        text=True,
        check=True,
    )
    for command in ("run", "synth", "convert"):
        assert f"    {command} " in done.stdout


def test_loopback_discovery_is_our_launchers_default_not_the_nodes() -> None:
    # (that the installed nodes find the profile in the install space: test_colcon.py)
    node = node_environment({})
    assert "ROS_AUTOMATIC_DISCOVERY_RANGE" not in node  # the user's setting, or ROS's default
    profile = Path(node["FASTRTPS_DEFAULT_PROFILES_FILE"])
    assert "<segment_size>33554432</segment_size>" in profile.read_text()
    env = ros_environment({}, domain_id=17)
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST" and env["ROS_DOMAIN_ID"] == "17"
    subnet = ros_environment({"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"})
    assert subnet["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"  # opting out


def test_a_regular_wheel_installs_the_ament_layout(tmp_path: Path) -> None:
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(tmp_path),
            str(REPO),
        ],
        check=True,
        capture_output=True,
    )
    (wheel,) = tmp_path.glob("gevbev_ros-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    data = "gevbev_ros-0.1.0.data/data/"
    for expected in (
        "share/ament_index/resource_index/packages/gevbev_ros",
        "share/gevbev_ros/package.xml",
        "share/gevbev_ros/config/fastdds_shm.xml",
        "lib/gevbev_ros/bag_play",
    ):
        assert data + expected in names, expected
    assert "gevbev_core/data/types.py" in names
