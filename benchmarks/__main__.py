"""`python -m benchmarks` (make bench): every benchmark in turn, records into docs/benchmarks/."""

from __future__ import annotations

import subprocess
import sys

BENCHMARKS = [
    ["benchmarks.bench_synth"],
    ["benchmarks.bench_convert"],
    ["benchmarks.bench_backbone"],
    ["benchmarks.bench_model"],
    ["benchmarks.bench_cpm"],
]


def main() -> int:
    failed = []
    for module in BENCHMARKS:
        print(f"== {' '.join(module)}", flush=True)
        if subprocess.run([sys.executable, "-m", *module], check=False).returncode != 0:
            failed.append(module[0])
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
