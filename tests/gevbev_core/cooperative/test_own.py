"""OwnShares: the ego's own stage-two parts by frame, and waiting for proposals that trail."""

from __future__ import annotations

import threading
import time

import numpy as np

from gevbev_core.cooperative import OwnShares


def test_share_by_frame_and_the_oldest_dropped() -> None:
    own = OwnShares(keep=2)
    assert own.share(1) is None
    for stamp in (1, 2, 3):
        own.add_proposals(stamp, np.full((1, 7), stamp), np.array([0.5]))
    assert own.share(1) is None  # only the 2 newest frames are kept
    share = own.share(3)
    assert share is not None and share.boxes[0, 0] == 3 and share.keypoints is None
    assert share.scores.dtype == np.float64 and not own.has_keypoints(3)


def test_share_waits_for_proposals_another_thread_adds() -> None:
    own = OwnShares()
    later = threading.Timer(0.03, own.add_proposals, (7, np.zeros((2, 7)), np.ones(2)))
    later.start()
    t = time.monotonic()
    share = own.share(7, wait_s=1.0)
    assert share is not None and len(share.boxes) == 2
    assert time.monotonic() - t < 0.5  # returned when they came, not at the end of the wait
    t = time.monotonic()
    assert own.share(8, wait_s=0.05) is None and time.monotonic() - t >= 0.05
