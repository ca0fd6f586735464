"""The backend interface and registry (see the package docstring)."""
from __future__ import annotations

import importlib
from concurrent.futures import Executor
from dataclasses import dataclass, field
from typing import Any, Callable

from gtl_pipeline.checks import ConfigError

# name -> module defining BACKEND_SPEC (imported on first use: a cluster library is only needed if used)
BUILTIN = {
    "local": "orchestrator.executors.local",
    "process": "orchestrator.executors.local",  # the name used before 'local'; same backend
    "serial": "orchestrator.executors.serial",
}
_REGISTRY: dict[str, str] = dict(BUILTIN)


@dataclass(frozen=True)
class BackendSpec:
    """What a backend module declares: a factory, the worker-loss exceptions, the options it accepts."""

    name: str
    factory: Callable[[int, dict], Executor]  # (workers, options) -> Executor
    loss_types: tuple[type[BaseException], ...] = ()
    options: dict[str, str] = field(default_factory=dict)  # option -> one-line doc
    check_options: Callable[[dict], None] | None = None


@dataclass
class Backend:
    """A configured backend: creates fresh executors (after a worker loss, the dispatcher asks again)."""

    spec: BackendSpec
    workers: int
    options: dict[str, Any]

    def create(self) -> Executor:
        return self.spec.factory(self.workers, dict(self.options))

    def is_worker_loss(self, exc: BaseException) -> bool:
        return isinstance(exc, self.spec.loss_types)

    def shutdown(self, executor: Executor) -> None:
        executor.shutdown(wait=True, cancel_futures=True)


def register(name: str, module: str) -> None:
    _REGISTRY[name] = module


def names() -> list[str]:
    return sorted(_REGISTRY)


def get_backend(name: str) -> BackendSpec:
    if name not in _REGISTRY:
        raise ConfigError(f"execution.executor: unknown executor {name!r} (known: {', '.join(names())})")
    return importlib.import_module(_REGISTRY[name]).BACKEND_SPEC


def check_execution(execution) -> BackendSpec:
    """Check `execution.executor` and `execution.options` before anything is written."""
    spec = get_backend(execution.executor)
    unknown = sorted(set(execution.options) - set(spec.options))
    if unknown:
        allowed = ", ".join(sorted(spec.options)) or "none"
        raise ConfigError(f"execution.options.{unknown[0]}: unknown option for executor {execution.executor!r} "
                          f"(allowed: {allowed})")
    if spec.check_options is not None:
        spec.check_options(dict(execution.options))
    return spec


def make_backend(execution) -> Backend:
    return Backend(check_execution(execution), execution.n_workers, dict(execution.options))
