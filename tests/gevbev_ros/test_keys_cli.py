"""`gevbev keys init / issue / show` through the command line."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from gevbev_core.trust import Gate, SignerKind, load_ca, load_identity
from gevbev_ros.cli import main


@dataclass
class Done:
    returncode: int
    stdout: str
    stderr: str


@pytest.fixture
def gevbev(capsys: pytest.CaptureFixture[str]):  # type: ignore[no-untyped-def]
    """`gevbev keys ARGS` in this process: (exit code, stdout, stderr)."""

    def run(*args: str) -> Done:
        code = main(["keys", *args])
        out = capsys.readouterr()
        return Done(code, out.out, out.err)

    return run


def test_the_installed_command_runs(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "gevbev_ros.cli", "keys", "init", str(tmp_path / "k")],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0 and (tmp_path / "k" / "ca.cert").is_file(), done.stderr


def test_init_issue_show_and_the_nodes_gate_reads_the_store(gevbev, tmp_path: Path) -> None:
    store = tmp_path / "keys"
    done = gevbev("init", str(store))
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("ca      gevbev demo CA")
    done = gevbev("issue", str(store), "--vehicle", "641", "650", "--hours", "2")
    assert done.returncode == 0, done.stderr
    cert = load_identity(store, "650").certificate
    assert cert.valid_until - cert.valid_from == 7200 and cert.issuer == load_ca(store).digest()
    shown = gevbev("show", str(store)).stdout.splitlines()
    assert [line.split()[:2] for line in shown] == [
        ["ca", "gevbev"],
        ["vehicle", "641"],
        ["vehicle", "650"],
    ]
    assert f"digest {cert.digest().hex()}" in shown[2] and shown[2].endswith("119 B")
    gate = Gate.open("enforce", store, "641")
    assert gate.sign(b"body").signer is SignerKind.CERTIFICATE


def test_errors_name_the_file_and_what_to_do(gevbev, tmp_path: Path) -> None:
    done = gevbev("issue", str(tmp_path / "none"), "--vehicle", "641")
    assert done.returncode == 1
    assert "ca.cert: no CA certificate (create it: gevbev keys init" in done.stderr
    assert gevbev("init", str(tmp_path / "k")).returncode == 0
    done = gevbev("init", str(tmp_path / "k"))
    assert done.returncode == 1 and "exists: use another directory" in done.stderr
    done = gevbev("issue", str(tmp_path / "k"))
    assert done.returncode == 1 and "--vehicle ID" in done.stderr
