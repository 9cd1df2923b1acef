"""NewestOnly: the newest item is processed, one offered while the worker is busy replaces the
waiting one, a failure goes to on_error and the worker goes on."""

from __future__ import annotations

import threading

from gevbev_ros.newest import NewestOnly


def test_the_newest_item_replaces_the_waiting_one_and_failures_are_reported() -> None:
    started, release = threading.Event(), threading.Event()
    done: list[int] = []
    errors: list[tuple[int, str]] = []
    finished = threading.Semaphore(0)

    def process(item: int) -> None:
        if item == 1:  # holds the worker until the test has offered 2 and 3
            started.set()
            release.wait(5)
        if item == 4:
            finished.release()
            raise ValueError("bad item")
        done.append(item)
        finished.release()

    worker = NewestOnly(process, lambda item, exc: errors.append((item, str(exc))))
    try:
        assert worker.offer(1) is False
        assert started.wait(5)
        assert worker.offer(2) is False and worker.waiting  # waits while 1 runs
        assert worker.offer(3) is True  # replaces 2: a drop
        release.set()
        assert finished.acquire(timeout=5) and finished.acquire(timeout=5)
        assert done == [1, 3]
        assert worker.offer(4) is False
        assert finished.acquire(timeout=5)
        assert worker.offer(5) is False  # the worker survived the failure
        assert finished.acquire(timeout=5)
    finally:
        worker.close()
    assert done == [1, 3, 5]
    assert errors == [(4, "bad item")]
