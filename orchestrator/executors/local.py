"""'local': a process pool on this machine, one worker per core (the embedded default).

One solver per process (Ipopt + MUMPS is not thread-safe); spawn gives each worker a clean
interpreter (no inherited torch/OpenMP thread state). A killed worker breaks the pool
(`BrokenProcessPool`): that is this backend's worker loss.
"""
from __future__ import annotations

import multiprocessing as mp
import os
from concurrent.futures import Executor, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

from .base import BackendSpec


def _init_worker() -> None:
    # Solvers own the cores; BLAS/torch threads inside workers would only oversubscribe them.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"


def create(workers: int, options: dict) -> Executor:
    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_init_worker)


BACKEND_SPEC = BackendSpec(name="local", factory=create, loss_types=(BrokenProcessPool,))
