"""keep_freed_memory: glibc accepts the settings (Debian's libc is glibc)."""

from __future__ import annotations

import platform

import pytest

from gevbev_core.memory import keep_freed_memory


def test_glibc_accepts_the_malloc_settings() -> None:
    if platform.libc_ver()[0] != "glibc":
        pytest.skip("not glibc")
    assert keep_freed_memory() is True
