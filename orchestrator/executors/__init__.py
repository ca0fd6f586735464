"""Executor backends behind `concurrent.futures.Executor`, one module each, found by name.

A backend module defines `BACKEND`, a `Backend`: how to create its executor from the worker count
and the config's `execution.options`, which exceptions mean "a worker was lost" (the dispatcher
resends those shards once), and how to shut it down. The registry maps names to modules, like
submitit's plugins; a new backend is one module and one line here.
"""
from __future__ import annotations

from .base import Backend, BackendSpec, check_execution, get_backend, make_backend, names, register

__all__ = ["Backend", "BackendSpec", "check_execution", "get_backend", "make_backend", "names", "register"]
