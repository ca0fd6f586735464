"""Executor backends behind `concurrent.futures.Executor`, one module each, found by name.

A backend module defines `BACKEND_SPEC`, a `BackendSpec`: how to create its executor from the
worker count and the config's `execution.options`, which exceptions mean "a worker was lost" (the
dispatcher resends those shards), and how to shut it down. `BACKENDS` (executors/base.py) is the
registry helper that problems and methods use too (gtl_pipeline/registry.py): a new backend is one
module and one line in `base.BUILTIN`, or an installed package's entry point in the group
`gtl_pipeline.executors` ("name = package.module:BACKEND_SPEC").
"""
from __future__ import annotations

from .base import BACKENDS, Backend, BackendSpec, check_execution, get_backend, make_backend, names, register

__all__ = ["BACKENDS", "Backend", "BackendSpec", "check_execution", "get_backend", "make_backend", "names",
           "register"]
