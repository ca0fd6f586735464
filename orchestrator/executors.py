"""Executors behind `concurrent.futures.Executor`: the orchestrator never knows which backend runs a shard.

'process' is a local pool (one worker per core, one solver per process: Ipopt + MUMPS is not
thread-safe). 'serial' runs inline, for debugging and for tests that must see exceptions directly.
Cluster backends (Dask's `Client.get_executor()`, a Slurm array executor) plug in here.
"""
from __future__ import annotations

import multiprocessing as mp
import os
from concurrent.futures import Executor, Future, ProcessPoolExecutor


def _init_worker() -> None:
    # Solvers own the cores; BLAS/torch threads inside workers would only oversubscribe them.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"


class SerialExecutor(Executor):
    """Runs each call inline at submit time; futures are already done."""

    def submit(self, fn, /, *args, **kwargs) -> Future:
        fut: Future = Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - delivered through the future, like a pool would
            fut.set_exception(exc)
        return fut


def make_executor(kind: str, workers: int) -> Executor:
    if kind == "serial" or workers <= 1 and kind != "process":
        return SerialExecutor()
    if kind == "process":
        # spawn: a clean interpreter per worker (no inherited torch/OpenMP thread state).
        return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                   initializer=_init_worker)
    raise ValueError(f"execution.executor: unknown executor {kind!r}")
