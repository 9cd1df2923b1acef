"""Write a benchmark's figures to docs/benchmarks/<name>.md with date, machine and command."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from datetime import UTC, datetime
from pathlib import Path

DOCS = Path(__file__).resolve().parent.parent / "docs" / "benchmarks"


def machine() -> str:
    """'<cpu model>, <n> cores, <RAM> GiB, <os>' of this machine."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GiB, {platform.platform()}"


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        )
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return out.stdout.strip()


def write_record(name: str, title: str, table: list[dict[str, object]], notes: str = "") -> Path:
    """docs/benchmarks/<name>.md: a markdown table of `table` rows (same keys) plus context."""
    DOCS.mkdir(parents=True, exist_ok=True)
    keys = list(table[0]) if table else []
    lines = [
        f"# {title}",
        "",
        f"- date: {datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')}",
        f"- machine: {machine()}",
        f"- commit: {git_commit()}",
        f"- command: `python -m benchmarks.{name} {' '.join(sys.argv[1:])}`".rstrip(),
        "",
        "| " + " | ".join(keys) + " |",
        "|" + "---|" * len(keys),
    ]
    lines += ["| " + " | ".join(str(row[k]) for k in keys) + " |" for row in table]
    if notes:
        lines += ["", notes.strip()]
    path = DOCS / f"{name}.md"
    path.write_text("\n".join(lines) + "\n")
    return path
