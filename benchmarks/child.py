"""One benchmark child: a script run in another source tree, its result the last stdout line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


@contextmanager
def worktrees(tmp: Path, commits: Mapping[str, str]) -> Iterator[dict[str, Path]]:
    """name -> a temporary detached git worktree of this repository at commits[name], under
    tmp; every one added is removed again on exit, also after an error."""
    git = ["git", "-C", str(ROOT), "worktree"]
    paths: dict[str, Path] = {}
    try:
        for name, commit in commits.items():
            path = tmp / f"worktree-{len(paths)}"
            subprocess.run([*git, "add", "--detach", "-q", str(path), commit], check=True)
            paths[name] = path
        yield paths
    finally:
        for path in paths.values():
            subprocess.run([*git, "remove", "--force", str(path)], check=False)


def run_json_child(
    name: str, code: Path, script: str, arg: dict[str, Any], env: dict[str, str]
) -> dict[str, Any]:
    """Run `script` with the tree `code` first on sys.path and `arg` as its JSON argv[1];
    `env` is added to this process's environment. Returns the JSON of its last stdout line;
    a failed child raises RuntimeError with its stderr."""
    done = subprocess.run(
        [sys.executable, "-c", script, json.dumps(arg)],
        capture_output=True,
        text=True,
        check=False,
        cwd=code,
        env={**os.environ, "PYTHONPATH": str(code), **env},
    )
    if done.returncode != 0:
        raise RuntimeError(f"{name} child ({code}, {arg}) failed:\n{done.stderr}")
    return dict(json.loads(done.stdout.strip().splitlines()[-1]))
