"""Child processes of the demo: started with the ROS environment, watched, stopped cleanly."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

SHM_DIR = Path("/dev/shm")


@dataclass
class Child:
    """A running child: its output lines are echoed with a prefix and kept for inspection."""

    name: str
    proc: subprocess.Popen[str]
    lines: deque[str] = field(default_factory=lambda: deque(maxlen=2000))
    echo: bool = True
    _reader: threading.Thread | None = None
    _new_line: threading.Condition = field(default_factory=threading.Condition)

    def start_reader(self) -> None:
        def read() -> None:
            assert self.proc.stdout is not None
            for raw in self.proc.stdout:
                line = raw.rstrip("\n")
                with self._new_line:
                    self.lines.append(line)
                    self._new_line.notify_all()
                if self.echo:
                    print(f"[{self.name}] {line}", flush=True)
            with self._new_line:  # the output ended: waiters look at the process
                self._new_line.notify_all()

        self._reader = threading.Thread(target=read, daemon=True)
        self._reader.start()

    def wait_until(self, done: Callable[[list[str]], bool], timeout: float) -> bool:
        """Wait until done(the lines so far) holds: True; False when the process ended
        without it or after `timeout` s. Woken by each new line (no polling)."""
        deadline = time.monotonic() + timeout
        with self._new_line:
            while not done(list(self.lines)):
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    return done(list(self.lines))
                self._new_line.wait(min(left, 0.5))
        return True

    def wait_for_line(self, text: str, timeout: float) -> bool:
        return self.wait_until(lambda lines: any(text in line for line in lines), timeout)

    def send(self, line: str) -> None:
        """Write one line to the child's stdin (started with stdin=True)."""
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def stop(self, timeout: float = 10.0) -> int:
        """SIGINT, then SIGTERM, then SIGKILL; the exit code (negative: killed by a signal)."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if self.proc.poll() is not None:
                break
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                continue
        code = self.proc.wait()
        if self._reader is not None:
            self._reader.join(5)
        return code


class ProcessGroup:
    """Starts Python children with one environment and stops them all (no orphans)."""

    def __init__(self, env: dict[str, str], *, echo: bool = True) -> None:
        self.env = env
        self.echo = echo
        self.children: list[Child] = []
        self.shm_before = shm_files()
        self.shm_used: set[str] = set()

    def start(
        self,
        name: str,
        args: list[str],
        *,
        prefix: Sequence[str] = (),
        env: dict[str, str] | None = None,
        stdin: bool = False,
    ) -> Child:
        """Start `python args...` (after `prefix`, e.g. `ip netns exec NS`) with the group's
        environment or `env`; stdin: a pipe the caller writes to (else /dev/null)."""
        proc = subprocess.Popen(
            [*prefix, sys.executable, *args],
            env=self.env if env is None else env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
            text=True,
            start_new_session=True,  # our Ctrl-C goes to us; we stop the children ourselves
        )
        child = Child(name, proc, echo=self.echo)
        child.start_reader()
        self.children.append(child)
        return child

    def peak_rss_mb(self) -> dict[str, float]:
        """Peak resident memory (VmHWM, MiB) of every child still running, by name."""
        out = {}
        for child in self.children:
            if child.proc.poll() is None:
                try:
                    status = Path(f"/proc/{child.proc.pid}/status").read_text()
                except OSError:
                    continue
                for line in status.splitlines():
                    if line.startswith("VmHWM:"):
                        out[child.name] = round(int(line.split()[1]) / 1024, 1)
        return out

    def stop_all(self) -> dict[str, int]:
        # which shared-memory files our children use, noted while they still run: other
        # programs on the host create and leave their own meanwhile
        for child in self.children:
            if child.proc.poll() is None:
                self.shm_used |= _shm_mapped_by(child.proc.pid)
        codes = {}
        for child in reversed(self.children):
            codes[child.name] = child.stop()
        return codes

    def stale_shm(self) -> list[str]:
        """Shared-memory files our children created or used that outlive them unused."""
        ours = (shm_files() - self.shm_before) & self.shm_used
        return sorted(f for f in ours if not _shm_in_use(f))


def shm_files() -> set[str]:
    if not SHM_DIR.is_dir():
        return set()
    return {
        p.name for p in SHM_DIR.iterdir() if p.name.startswith(("fastrtps_", "fast_datasharing"))
    }


def _shm_mapped_by(pid: int) -> set[str]:
    """Names of the /dev/shm files process `pid` maps or holds open."""
    prefix = str(SHM_DIR) + "/"
    out = set()
    try:
        for line in Path(f"/proc/{pid}/maps").read_text().splitlines():
            path = line.split(maxsplit=5)[-1] if line.count(" ") >= 5 else ""
            if path.startswith(prefix):
                out.add(path[len(prefix) :])
        for fd in Path(f"/proc/{pid}/fd").iterdir():
            target = os.readlink(fd)
            if target.startswith(prefix):
                out.add(target[len(prefix) :])
    except OSError:
        pass
    return out


def _shm_in_use(name: str) -> bool:
    """Whether any live process maps or holds open /dev/shm/<name>."""
    target = str(SHM_DIR / name)
    for proc_dir in Path("/proc").glob("[0-9]*"):
        try:
            if target in (proc_dir / "maps").read_text():
                return True
            if any(os.readlink(fd) == target for fd in (proc_dir / "fd").iterdir()):
                return True
        except OSError:
            continue
    return False
