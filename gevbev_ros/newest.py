"""A worker thread that processes only the newest item: a sensor input's latest-only queue."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Generic, TypeVar

__all__ = ["NewestOnly"]

T = TypeVar("T")


class NewestOnly(Generic[T]):
    """Runs process(item) on its own thread for the newest item offered: one offered while the
    thread works replaces the waiting one (offer returns True: a drop). An exception from
    process goes to on_error with its item; the thread goes on."""

    def __init__(
        self,
        process: Callable[[T], None],
        on_error: Callable[[T, Exception], None],
        name: str = "worker",
    ) -> None:
        self.process, self.on_error = process, on_error
        self._lock, self._wake, self._stopping = threading.Lock(), threading.Event(), False
        self._item: T | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def offer(self, item: T) -> bool:
        """Queue `item` for the thread; True when it replaced one not yet taken."""
        with self._lock:
            replaced, self._item = self._item is not None, item
        self._wake.set()
        return replaced

    @property
    def waiting(self) -> bool:
        """An item is queued and not taken yet."""
        with self._lock:
            return self._item is not None

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop after the item being processed (the waiting one is dropped)."""
        self._stopping = True
        self._wake.set()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while not self._stopping:
            if not self._wake.wait(0.2):
                continue
            self._wake.clear()
            with self._lock:
                item, self._item = self._item, None
            if item is None:
                continue
            try:
                self.process(item)
            except Exception as exc:
                self.on_error(item, exc)
