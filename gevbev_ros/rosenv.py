"""The process environment every gevbev ROS process runs with (DDS profile, discovery, index)."""

from __future__ import annotations

import os
import random
import sys
from collections.abc import Mapping
from pathlib import Path

PACKAGE = "gevbev_ros"
REPO_ROOT = Path(__file__).resolve().parent.parent
PROFILE_NAME = "fastdds_shm.xml"


def ensure_ament_prefix() -> None:
    """The pip ROS wheels don't set AMENT_PREFIX_PATH; ament_index needs it: use this prefix."""
    if not os.environ.get("AMENT_PREFIX_PATH"):
        os.environ["AMENT_PREFIX_PATH"] = sys.prefix


def package_share(package: str) -> Path | None:
    """share/<package> found through the ament index, or None."""
    from ament_index_python.packages import PackageNotFoundError, get_package_share_directory

    ensure_ament_prefix()
    try:
        return Path(get_package_share_directory(package))
    except (PackageNotFoundError, ValueError):
        return None


def share_dir() -> Path:
    """share/gevbev_ros of the install prefix, or the source tree when not installed there."""
    share = package_share(PACKAGE)
    return share if share is not None and (share / "config").is_dir() else REPO_ROOT


def sample_bag() -> Path:
    """The embedded sample bag: share/gevbev_ros/bags/sample of the install space (colcon,
    `make env`), else the source tree's bags/sample."""
    share = package_share(PACKAGE)
    installed = share / "bags" / "sample" if share is not None else None
    if installed is not None and (installed / "metadata.yaml").is_file():
        return installed
    return REPO_ROOT / "bags" / "sample"


def config_path(name: str) -> Path:
    """A file shipped in config/ (DDS profile, node parameter YAML)."""
    return share_dir() / "config" / name


def random_domain_id(rng: random.Random | None = None) -> int:
    """A DDS domain id drawn from GEVBEV_DOMAIN_RANGE ("LO-HI", inclusive; default 1-100).

    Several test runs or demos on one host each take their own range so they never share a
    domain (loopback discovery still reaches every process of the host on the same id).
    """
    text = os.environ.get("GEVBEV_DOMAIN_RANGE", "1-100")
    try:
        lo, hi = (int(v) for v in text.split("-"))
    except ValueError:
        raise ValueError(f"GEVBEV_DOMAIN_RANGE={text!r}: expected LO-HI, e.g. 101-130") from None
    if not 0 <= lo <= hi <= 232:
        raise ValueError(f"GEVBEV_DOMAIN_RANGE={text!r}: needs 0 <= LO <= HI <= 232 (Fast DDS)")
    return (rng or random.Random()).randint(lo, hi)


def node_environment(base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment defaults a node sets for itself: the shipped shared-memory profile (from
    the install space's share/gevbev_ros/config, the source tree when not installed), Fast DDS,
    AMENT_PREFIX_PATH. Discovery is left as the user has it: loopback-only is a default of our
    launcher, demo and tests (ros_environment), not of the nodes.

    Values already set in `base` win. AMENT_PREFIX_PATH must name the prefix holding the ROS
    wheels for ament_index to find packages (the wheels don't set it).
    """
    env = dict(os.environ if base is None else base)
    env.setdefault("AMENT_PREFIX_PATH", sys.prefix)
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    if "FASTRTPS_DEFAULT_PROFILES_FILE" not in env:
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(config_path(PROFILE_NAME))
    # Busy-waiting OpenMP threads make 2-thread torch many times slower on shared cores.
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    return env


def ros_environment(
    base: Mapping[str, str] | None = None, *, domain_id: int | None = None
) -> dict[str, str]:
    """Environment for the processes our launcher, demo and tests start: node_environment
    plus loopback-only discovery (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST unless `base` says
    otherwise) and, when given, the DDS domain."""
    env = node_environment(base)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(domain_id)
    return env


def apply_ros_environment() -> None:
    """Fill this process's environment (before rclpy.init) with node_environment()'s
    defaults."""
    for key, value in node_environment().items():
        os.environ.setdefault(key, value)
