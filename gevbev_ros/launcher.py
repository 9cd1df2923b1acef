"""`gevbev run PKG EXE`: finds <prefix>/lib/PKG/EXE through the ament index, as `ros2 run` does."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from gevbev_ros.rosenv import ensure_ament_prefix, ros_environment


class ExecutableNotFoundError(LookupError):
    """The package or the executable is not in the ament index."""


def resolve_executable(package: str, executable: str) -> Path:
    """Path of `executable` of `package`: <prefix>/lib/<package>/<executable>."""
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix

    ensure_ament_prefix()
    try:
        prefix = Path(get_package_prefix(package))
    except PackageNotFoundError as exc:
        raise ExecutableNotFoundError(
            f"package '{package}' not found in AMENT_PREFIX_PATH="
            f"{os.environ.get('AMENT_PREFIX_PATH')}; run `make env` to install it"
        ) from exc
    lib_dir = prefix / "lib" / package
    path = lib_dir / executable
    if not (path.is_file() and os.access(path, os.X_OK)):
        available = sorted(p.name for p in lib_dir.iterdir()) if lib_dir.is_dir() else []
        raise ExecutableNotFoundError(
            f"no executable '{executable}' in {lib_dir}; "
            f"available: {', '.join(available) or 'none'}"
        )
    return path


def exec_executable(package: str, executable: str, args: list[str]) -> None:
    """Replace this process by the executable (run with this interpreter) with the ROS env."""
    path = resolve_executable(package, executable)
    env = ros_environment()
    os.execve(sys.executable, [sys.executable, str(path), *args], env)
