"""A ROS 2 workspace as a user builds it: the repository in src/, colcon (a pinned dev
dependency) over this venv as underlay, the README's one command. Both packages build, and the
installed cav_node and ego_node start from install/ with the DDS profile of the install space
(no source-tree path at run time) and meet over DDS."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import rclpy
from rclpy.context import Context

from gevbev_ros.topics import cav_remaps, ego_remaps, node_arguments, vehicle_namespace

from .test_names import _graph

REPO = Path(__file__).resolve().parents[2]
VENV = Path(sys.prefix)
#: the README's command (docs: "Building in a ROS 2 workspace")
BUILD = [
    "colcon", "build", "--base-paths", "src/gevbev", "src/gevbev/msg_schemas",
    "--cmake-args", "-DBUILD_TESTING=OFF", f"-DPython3_EXECUTABLE={VENV}/bin/python",
]  # fmt: skip


def _copy_checkout(dst: Path) -> None:
    """The files of this checkout git knows or would add (no venv, no build output)."""
    listed = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard", "-z"],
        cwd=REPO, capture_output=True, check=True,
    ).stdout  # fmt: skip
    for name in filter(None, listed.decode().split("\0")):
        src = REPO / name
        if src.is_file():
            (dst / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / name)


@pytest.mark.ros
def test_colcon_workspace_builds_and_installed_nodes_start(
    tmp_path, ros_env, monkeypatch, checkpoint
) -> None:
    ws = tmp_path / "ws"
    _copy_checkout(ws / "src" / "gevbev")
    env = {k: v for k, v in ros_env.items() if k != "FASTRTPS_DEFAULT_PROFILES_FILE"}
    env["AMENT_PREFIX_PATH"] = str(VENV)  # the venv is the underlay (the ROS wheels)
    env["PATH"] = f"{VENV}/bin:{os.environ['PATH']}"
    build = subprocess.run(
        BUILD, cwd=ws, env=env, capture_output=True, text=True, timeout=1500, check=False
    )
    assert build.returncode == 0, build.stdout[-4000:] + build.stderr[-4000:]
    assert "2 packages finished" in build.stdout
    share = ws / "install" / "gevbev_ros" / "share" / "gevbev_ros"
    shipped_files = (
        "config/fastdds_shm.xml", "config/cav_node.yaml", "launch/gevbev.launch.py",
        "bags/sample/metadata.yaml", "bags/sample/sample.mcap",
    )  # fmt: skip
    for shipped in shipped_files:
        assert (share / shipped).is_file(), shipped

    def installed(script: str) -> list[str]:
        """bash running `script` after sourcing the workspace, as a user's shell would."""
        return ["bash", "-c", f"source install/setup.bash && {script}"]

    where = subprocess.run(
        installed(
            "python -c 'import gevbev_ros, gevbev_msgs.msg; from gevbev_ros.rosenv import "
            'node_environment as e, sample_bag; print(gevbev_ros.__file__); '
            'print(gevbev_msgs.msg.__file__); print(sample_bag());'
            " print(e({})[\"FASTRTPS_DEFAULT_PROFILES_FILE\"])'"
        ),
        cwd=ws, env=env, capture_output=True, text=True, check=True, timeout=120,
    )  # fmt: skip
    code, msgs, bag, profile = where.stdout.split()
    for path in (code, msgs, bag, profile):
        assert path.startswith(str(ws / "install")), where.stdout
    assert profile == str(share / "config" / "fastdds_shm.xml")
    assert bag == str(share / "bags" / "sample")  # the demo's default bag, by the share
    assert "<segment_size>33554432</segment_size>" in Path(profile).read_text()

    lib = "install/gevbev_ros/lib/gevbev_ros"
    cav_args = node_arguments(
        namespace=vehicle_namespace("5"), remaps=cav_remaps("5"),
        params={"cav_id": "5", "checkpoint": checkpoint, "threads": 1},
    )  # fmt: skip
    ego_args = node_arguments(
        namespace=vehicle_namespace("5"), remaps=ego_remaps("5", ["6"], ["cpm_all"]),
        params={"ego_id": "5", "cavs": ["6"], "modes": ["cpm_all"], "stage_two": False},
    )  # fmt: skip
    procs = [
        subprocess.Popen(
            installed(f"exec {lib}/{exe} " + " ".join(f"'{a}'" for a in args)),
            cwd=ws,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for exe, args in (("cav_node", cav_args), ("ego_node", ego_args))
    ]
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("colcon_probe", context=context)
    try:
        pubs, _ = _graph(node, "cav_node", "/cav_5", timeout=120)
        assert "/cav_5/evidential_map" in pubs
        pubs, _ = _graph(node, "ego_node", "/cav_5", timeout=120)
        assert "/ego/fused_map" in pubs
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        outs = []
        for proc in procs:
            proc.send_signal(signal.SIGINT)
            try:
                outs.append(proc.communicate(timeout=60)[0])
            except subprocess.TimeoutExpired:
                proc.kill()
                outs.append(proc.communicate()[0])
    for out, proc, name in zip(outs, procs, ("cav_5", "ego"), strict=True):
        assert proc.returncode == 0, out
        assert "ready" in out and "XMLPARSER" not in out and "realpath" not in out, out
        assert str(REPO) not in out, name  # nothing of the source tree at run time
