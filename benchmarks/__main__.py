"""`python -m benchmarks [NAME ...]` (make bench): the benchmarks in turn; each one's printed
figures go to docs/benchmarks/<name>.md with date, machine and command (bench_convert and
bench_model write their own tables there)."""

from __future__ import annotations

import subprocess
import sys
from datetime import UTC, datetime

from benchmarks.record import DOCS, git_commit, machine

BENCHMARKS = [
    "bench_synth",
    "bench_data",
    "bench_train",
    "bench_convert",
    "bench_backbone",
    "bench_model",
    "bench_cpm",
    "bench_cpm_latency",
    "bench_security",
]
WRITE_OWN_RECORD = {
    "bench_convert",
    "bench_data",
    "bench_train",
    "bench_model",
    "bench_cpm_latency",
    "bench_security",
}


def main() -> int:
    names = sys.argv[1:] or BENCHMARKS
    unknown = sorted(set(names) - set(BENCHMARKS))
    if unknown:
        print(f"unknown benchmarks {unknown}; choose from {BENCHMARKS}", file=sys.stderr)
        return 2
    failed = []
    for name in names:
        print(f"== {name}", flush=True)
        cmd = [sys.executable, "-m", f"benchmarks.{name}"]
        done = subprocess.run(cmd, capture_output=True, text=True, check=False)
        print(done.stdout, end="", flush=True)
        if done.returncode != 0:
            print(done.stderr, file=sys.stderr)
            failed.append(name)
            continue
        if name not in WRITE_OWN_RECORD:
            DOCS.mkdir(parents=True, exist_ok=True)
            (DOCS / f"{name}.md").write_text(
                f"# {name}\n\n- date: {datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')}\n"
                f"- machine: {machine()}\n- commit: {git_commit()}\n"
                f"- command: `python -m benchmarks.{name}`\n\n```\n{done.stdout.strip()}\n```\n"
            )
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
