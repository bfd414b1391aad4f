"""Keep freed memory in the process: glibc's malloc returns every large block to the OS at once.

The cpu preset's volumes are tens of MB each ([2, 32, 50^3] float32 is 32 MB). glibc serves blocks
that large with a fresh `mmap` and unmaps them when freed, so every forward pass page-faults its
volumes in again and the kernel zeroes each page: measured on the 2-core host, that is ~40% of a
training step and ~half of an inference forward (docs/performance.md; `bench/train_step.py --malloc
default`). Raising the mmap threshold and the trim threshold with `mallopt` makes those blocks come
from the heap and stay there for the next pass. The results are the same to the bit; the peak memory
is the same (the heap keeps what the pass needed). Elsewhere than glibc this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)
_TRIM_THRESHOLD = 2**31 - 1  # bytes free at the heap's top before glibc gives them back: never, in practice
# mmap thresholds to try, largest first (glibc refuses one above its build's limit): blocks up to this size
# come from the heap; 64 MiB holds the cpu preset's volumes, and larger thresholds measured no better
_MMAP_THRESHOLDS = (64 << 20, 32 << 20)
DISABLE_ENV = "MGPP_DEFAULT_MALLOC"  # set to 1 to leave glibc's defaults (to measure against them)

_applied: int | None = None


def keep_freed_memory() -> int:
    """Apply the thresholds once per process; returns the mmap threshold set (0: not glibc, or disabled)."""
    global _applied
    if _applied is not None:
        return _applied
    _applied = 0
    if os.environ.get(DISABLE_ENV) == "1":
        return 0
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (macOS, musl without mallopt)
        return 0
    for threshold in _MMAP_THRESHOLDS:
        if mallopt(_M_MMAP_THRESHOLD, threshold) == 1:
            mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD)
            _applied = threshold
            break
    return _applied
