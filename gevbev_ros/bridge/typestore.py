"""rosbags type store with gevbev_msgs registered from the same .msg files the ROS build uses."""

from __future__ import annotations

from functools import cache
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from gevbev_ros.rosenv import REPO_ROOT, package_share

MSG_PACKAGE = "gevbev_msgs"


def msg_dir() -> Path:
    """Directory of gevbev_msgs' .msg files: the installed share/ copy, else msg_schemas/msg."""
    share = package_share(MSG_PACKAGE)
    installed = share / "msg" if share is not None else None
    return installed if installed and installed.is_dir() else REPO_ROOT / "msg_schemas" / "msg"


def msg_definitions() -> dict[str, str]:
    """{'gevbev_msgs/msg/Name': .msg text} for every message of the package."""
    return {
        f"{MSG_PACKAGE}/msg/{path.stem}": path.read_text()
        for path in sorted(msg_dir().glob("*.msg"))
    }


@cache
def typestore() -> Typestore:
    """ROS 2 Jazzy type store plus gevbev_msgs (cached; treat as read-only)."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name, text in msg_definitions().items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store
