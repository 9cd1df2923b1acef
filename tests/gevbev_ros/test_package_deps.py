"""Every third-party module the package imports is declared: ROS packages and Debian Python
packages by rosdep key in package.xml, the pip-only rest on the README's pip line (pinned as
in requirements.txt); the launch file compiles."""

from __future__ import annotations

import ast
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
#: Python module -> rosdep key
ROSDEP = {
    "numpy": "python3-numpy", "yaml": "python3-yaml", "scipy": "python3-scipy",
    "matplotlib": "python3-matplotlib", "PIL": "python3-pil", "shapely": "python3-shapely",
    "tqdm": "python3-tqdm", "cryptography": "python3-cryptography",
}  # fmt: skip
ROS = {"rclpy", "rcl_interfaces", "builtin_interfaces", "ament_index_python", "launch",
       "launch_ros"}  # fmt: skip
#: Python module -> pip package (not packaged for apt ROS users)
PIP = {"torch": "torch", "spconv": "spconv", "rosbags": "rosbags", "mcap": "mcap",
       "mcap_ros2": "mcap-ros2-support"}  # fmt: skip
OURS = {"gevbev_core", "gevbev_ros", "gevbev_msgs", "benchmarks"}


def _imports() -> set[str]:
    files = [*REPO.glob("gevbev_core/**/*.py"), *REPO.glob("gevbev_ros/**/*.py"),
             *REPO.glob("launch/*.py")]  # fmt: skip
    names: set[str] = set()
    for path in files:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return names - set(sys.stdlib_module_names) - OURS - {"__future__"}


def test_every_import_is_declared() -> None:
    keys = {e.text for e in ET.parse(REPO / "package.xml").getroot().iter("exec_depend")}
    readme = REPO / "README.md"
    pip_line = next(x for x in readme.read_text().splitlines() if x.startswith("pip install "))
    pins = dict(
        line.split("==") for line in (REPO / "requirements.txt").read_text().splitlines()
        if "==" in line and not line.startswith("#")
    )  # fmt: skip
    for module in sorted(_imports()):
        if module.endswith("_msgs") or module in ROS:
            assert module in keys, f"package.xml lacks <exec_depend>{module}</exec_depend>"
        elif module in ROSDEP:
            assert ROSDEP[module] in keys, f"package.xml lacks {ROSDEP[module]} ({module})"
        else:
            assert module in PIP, f"{module}: neither a rosdep key nor on the README's pip line"
            pinned = f"{PIP[module]}=={pins[PIP[module]]}"
            assert re.search(rf"(^| ){re.escape(pinned)}( |$)", pip_line), pinned


def test_the_launch_file_compiles() -> None:
    path = REPO / "launch" / "gevbev.launch.py"
    compile(path.read_text(), str(path), "exec")  # a syntax error fails here
    functions = {
        n.name for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.FunctionDef)
    }
    assert "generate_launch_description" in functions
