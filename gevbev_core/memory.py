"""glibc malloc settings for the commands that train or run the model: keep freed memory
instead of returning it.

A training step or a forward pass allocates and frees the same large buffers every time. By
default glibc serves allocations above its mmap threshold with fresh mappings and trims the
heap top, so every step faults its memory in again page by page (docs/platform-notes.md:
~1M minor faults and over a second of system time per training step on this VM; ~20k faults
per CAV frame at inference). keep_freed_memory() fixes the mmap threshold at 32 MiB (where
glibc's dynamic threshold stops growing on 64-bit, DEFAULT_MMAP_THRESHOLD_MAX; a 1 GiB
threshold gave no gain in a one-off training check), disables trimming and pads heap growth,
so freed blocks are reused; the process keeps its peak heap. `gevbev train`, `gevbev eval`,
`gevbev cpm-sweep` and cav_node call it. Measured by `python -m benchmarks bench_train` and
`bench_model` (docs/benchmarks).
"""

from __future__ import annotations

import ctypes
import ctypes.util

__all__ = ["keep_freed_memory"]

# mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_TOP_PAD = -2
_M_MMAP_THRESHOLD = -3
#: glibc's DEFAULT_MMAP_THRESHOLD_MAX on 64-bit (4 MiB * sizeof(long)).
_MMAP_MAX = 32 * 2**20
_TOP_PAD = 256 * 2**20
_NO_TRIM = 2**31 - 1


def keep_freed_memory() -> bool:
    """Set the mallopt values above in this process; False where libc is not glibc (nothing
    is changed there)."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok = mallopt(_M_MMAP_THRESHOLD, _MMAP_MAX) == 1
    ok &= mallopt(_M_TRIM_THRESHOLD, _NO_TRIM) == 1
    ok &= mallopt(_M_TOP_PAD, _TOP_PAD) == 1
    return bool(ok)
