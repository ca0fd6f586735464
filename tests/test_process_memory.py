"""The solving process keeps MUMPS' workspace in the heap (problems/process_memory.py): set once on
glibc, left at glibc's defaults when asked, a no-op elsewhere."""
from __future__ import annotations

import platform
import subprocess
import sys

import pytest

from tests.conftest import ROOT

PROBE = """
import ctypes, sys
from gtl_pipeline.problems import process_memory as pm
first = pm.keep_freed_memory()
again = pm.keep_freed_memory()
# a 4 MB block: with the raised mmap threshold it comes from the heap (brk), not from an mmap
libc = ctypes.CDLL("libc.so.6")
libc.sbrk.restype = ctypes.c_void_p
libc.malloc.restype = ctypes.c_void_p
libc.sbrk.argtypes = [ctypes.c_long]
libc.malloc.argtypes = [ctypes.c_size_t]
before = libc.sbrk(0)
p = libc.malloc(4 << 20)
after = libc.sbrk(0)
print(first, again, after - before >= (4 << 20))
"""


def _probe(env_extra: dict) -> list[str]:
    import os

    env = {k: v for k, v in os.environ.items() if k != "GTL_MALLOC_DEFAULTS"} | env_extra
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, cwd=ROOT, env=env, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout.split()


@pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only")
def test_large_blocks_come_from_the_heap_once_set_and_from_mmap_by_default():
    assert _probe({}) == ["True", "True", "True"]  # set, idempotent, a 4 MB block grows the heap
    assert _probe({"GTL_MALLOC_DEFAULTS": "1"}) == ["False", "False", "False"]  # glibc's 128 kB threshold: an mmap
