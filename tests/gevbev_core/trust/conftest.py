from __future__ import annotations

from pathlib import Path

import pytest

from gevbev_core.trust import init_ca, issue


@pytest.fixture(scope="session")
def keys_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A key store: demo CA and vehicles 641, 650 (and 666, a fleet member turned spoofer)."""
    d = tmp_path_factory.mktemp("keys") / "store"
    init_ca(d)
    for vid in ("641", "650", "666"):
        issue(d, vid)
    return d
