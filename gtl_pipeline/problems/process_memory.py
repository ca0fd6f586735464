"""Keep freed heap memory in the solving process instead of handing it back to the kernel.

MUMPS allocates its factorisation workspace afresh in every Ipopt iteration. With glibc's default
thresholds (128 kB, adjusted upwards only as chunks are freed) a block of that size is an mmap,
and freeing it returns the pages: the next iteration then pays a page fault and a zeroed page for
every 4 kB again. `perf` on a walking solve put ~10% of its CPU time in the kernel for it
(clear_page, exc_page_fault). Raising glibc's mmap and trim thresholds keeps the workspace in the
heap across iterations and solves: 1.11-1.19x per walking solve (median of per-task ratios, 10-12
tasks, the same optima to the bit; README, "The solver layer and its speed"), at the price of a
resident set that stays at its peak (tens of MB for the walking KKT).

A process setting, made once by the solver's constructor; elsewhere than glibc (macOS, musl) it is
a no-op. `GTL_MALLOC_DEFAULTS=1` leaves glibc's defaults (what the benchmark compares against).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os

# mallopt parameters (malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
KEEP_BYTES = 1 << 30  # below this, blocks come from the heap and stay there when freed

_done: bool | None = None


def keep_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds once per process; True where they were set."""
    global _done
    if _done is not None:
        return _done
    _done = False
    if os.environ.get("GTL_MALLOC_DEFAULTS") == "1":
        return _done
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc
        return _done
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _done = bool(mallopt(M_MMAP_THRESHOLD, KEEP_BYTES)) and bool(mallopt(M_TRIM_THRESHOLD, KEEP_BYTES))
    return _done
