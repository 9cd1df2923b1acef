"""Fixtures for ROS tests: each test gets its own DDS domain on loopback."""

from __future__ import annotations

import os
import random
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from gevbev_ros.rosenv import random_domain_id, ros_environment

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def ros_env() -> dict[str, str]:
    """Environment for child processes: shipped DDS profile, loopback, a fresh domain id."""
    env = ros_environment(domain_id=random_domain_id(random.Random(os.getpid() ^ id(object()))))
    env["PYTHONUNBUFFERED"] = "1"
    return env


@pytest.fixture
def spawn(ros_env: dict[str, str]) -> Iterator[object]:
    """Start Python child processes with ros_env; all are killed at teardown if still alive."""
    procs: list[subprocess.Popen[str]] = []

    def start(*args: str, **kw: object) -> subprocess.Popen[str]:
        proc = subprocess.Popen(
            [sys.executable, *args],
            env=ros_env,
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            **kw,  # type: ignore[call-overload]
        )
        procs.append(proc)
        return proc

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


@pytest.fixture
def node(ros_env: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> Iterator[object]:
    """An rclpy node in this process, in its own context on the test's domain."""
    for key, value in ros_env.items():
        monkeypatch.setenv(key, value)
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context)
    n = rclpy.create_node("test_node", context=context)
    yield n
    n.destroy_node()
    rclpy.try_shutdown(context=context)


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A checkpoint of a randomly initialised model (stage one only): fast to load."""
    import torch

    from gevbev_core.model.checkpoint import save_checkpoint
    from gevbev_core.model.gevbev import GevBEV, ModelConfig

    torch.manual_seed(0)
    model = GevBEV(ModelConfig())
    path = tmp_path_factory.mktemp("ckpt") / "random.pt"
    save_checkpoint(path, {"model_config": model.config.to_dict(), "model": model.state_dict()})
    return path
