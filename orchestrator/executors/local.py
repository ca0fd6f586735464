"""'local': a process pool on this machine, one worker per core (the embedded default).

One solver per process (Ipopt + MUMPS is not thread-safe); spawn gives each worker a clean
interpreter (no inherited torch/OpenMP thread state). A killed worker breaks the pool
(`BrokenProcessPool`): that is this backend's worker loss.

Orphans: a worker exits by itself when the orchestrator dies, even by SIGKILL (which runs no
clean-up in the parent). On Linux the kernel sends it SIGKILL when its parent dies
(prctl PR_SET_PDEATHSIG, effective even while the solver holds the GIL); everywhere, a daemon
thread polls the parent pid and exits the process when it changes.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import threading
from concurrent.futures import Executor, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

from .base import WORKER_ENV, BackendSpec

PARENT_POLL_S = 0.5
_PR_SET_PDEATHSIG = 1


def _die_with_parent(parent_pid: int) -> None:
    """Exit this process as soon as `parent_pid` is no longer its parent."""
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # no prctl: the polling thread below still works
            pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)

    def watch() -> None:
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)
            threading.Event().wait(PARENT_POLL_S)

    threading.Thread(target=watch, name="gtl-parent-watch", daemon=True).start()


def _init_worker(parent_pid: int | None = None) -> None:
    os.environ.update(WORKER_ENV)
    if parent_pid is not None:
        _die_with_parent(parent_pid)


def create(workers: int, options: dict) -> Executor:
    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_init_worker,
                               initargs=(os.getpid(),))


def shutdown(executor: Executor, abandon: bool) -> None:
    if abandon:  # a worker is stuck in a shard nobody waits for any more: stop every worker now
        kill = getattr(executor, "kill_workers", None)  # Python >= 3.14
        if kill is not None:
            kill()
        else:
            for proc in list(getattr(executor, "_processes", {}).values()):
                proc.kill()
    executor.shutdown(wait=not abandon, cancel_futures=True)


def in_flight(workers: int, options: dict) -> int:
    """At most one shard per worker in the pool: when a worker dies the pool fails every call it holds,
    so a shard merely queued there would be counted as lost with it."""
    return workers


BACKEND_SPEC = BackendSpec(name="local", factory=create, loss_types=(BrokenProcessPool,), shutdown=shutdown,
                           bounded=True, in_flight=in_flight)
