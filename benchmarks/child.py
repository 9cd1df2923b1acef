"""One benchmark child: a script run in another source tree, its result the last stdout line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any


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
