"""'serial': runs each shard inline at submit time (debugging; tests that must see exceptions directly)."""
from __future__ import annotations

from concurrent.futures import Executor, Future

from .base import BackendSpec


class SerialExecutor(Executor):
    """Runs each call inline at submit time; futures are already done."""

    def submit(self, fn, /, *args, **kwargs) -> Future:
        fut: Future = Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - delivered through the future, like a pool would
            fut.set_exception(exc)
        return fut


def create(workers: int, options: dict) -> Executor:
    return SerialExecutor()


BACKEND_SPEC = BackendSpec(name="serial", factory=create)
