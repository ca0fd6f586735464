"""The backend interface and registry (see the package docstring)."""
from __future__ import annotations

from concurrent.futures import Executor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from gtl_pipeline.checks import ConfigError
from gtl_pipeline.registry import Registry

# name -> module defining BACKEND_SPEC (imported on first use: a cluster library is only needed if used)
BUILTIN = {
    "local": "orchestrator.executors.local",
    "process": "orchestrator.executors.local",  # the name used before 'local'; same backend
    "serial": "orchestrator.executors.serial",
    "dask": "orchestrator.executors.dask",
    "slurm": "orchestrator.executors.slurm",
}
# the registry problems and methods use too (gtl_pipeline/registry.py): plugin backends install as an
# entry point in the group `gtl_pipeline.executors` ("name = package.module:BACKEND_SPEC")
BACKENDS = Registry("executor", "execution.executor", {n: f"{m}:BACKEND_SPEC" for n, m in BUILTIN.items()},
                    group="gtl_pipeline.executors")

# Keys the orchestrator adds to the options a factory receives (a user may not set them).
CONTEXT_KEYS = ("run_dir",)

# Set in every worker of every backend (and in the plain array script): the solvers own the cores,
# BLAS/torch threads inside a one-solver worker would only oversubscribe them.
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def settle(fn, *args) -> None:
    """Set a future's state unless another thread (a poller, a callback, shutdown) already did."""
    from concurrent.futures import InvalidStateError

    try:
        fn(*args)
    except (RuntimeError, InvalidStateError):  # already done or cancelled (InvalidStateError is no RuntimeError)
        pass


@dataclass(frozen=True)
class BackendSpec:
    """What a backend module declares.

    factory(workers, options) -> Executor: `options` is the config's `execution.options` plus the
      context keys of CONTEXT_KEYS ('run_dir': the run directory, or None outside a run).
    loss_types: exceptions (from a future) that mean "a worker was lost", not "the shard failed": the
      dispatcher resends those shards.
    options: option name -> one-line doc; any other key under `execution.options` is a ConfigError.
    check_options(options): raises ConfigError naming `execution.options.<key>`; runs before anything is written.
    shutdown(executor, abandon): closes what the factory opened (a Dask client and its cluster...).
      `abandon` is true when shards are still running that nobody waits for (a timed-out shard): stop
      them rather than wait. Default: executor.shutdown(wait=not abandon, cancel_futures=True).
    recreate_on_loss: a worker loss breaks the executor (a process pool): once the shards in flight
      have landed, the dispatcher replaces it by a fresh one. False where the backend heals itself (Dask).
    bounded: the executor marks a future running before a worker takes it (ProcessPoolExecutor queues
      one call ahead): with a shard timeout on, the dispatcher keeps at most `workers` shards in flight
      so that a shard's clock starts when a worker starts it.
    in_flight(workers, options) -> int | None: at most this many shards submitted at once (None: all;
      an executor with `submit_many(fn, calls)` then gets them in one call, e.g. one Slurm job array).
    """

    name: str
    factory: Callable[[int, dict], Executor]  # (workers, options) -> Executor
    loss_types: tuple[type[BaseException], ...] = ()
    options: dict[str, str] = field(default_factory=dict)  # option -> one-line doc
    check_options: Callable[[dict], None] | None = None
    shutdown: Callable[[Executor, bool], None] | None = None
    recreate_on_loss: bool = True
    bounded: bool = False
    in_flight: Callable[[int, dict], int | None] | None = None
    # Options that run commands or code on this machine or a cluster (shell lines, job script
    # directives, a scheduler that sends back pickles): honoured only from the user's own config or
    # command line, never from a run directory's stored snapshot (someone else may have written it).
    trusted_only: tuple[str, ...] = ()


@dataclass
class Backend:
    """A configured backend: creates fresh executors (after a worker loss, the dispatcher asks again)."""

    spec: BackendSpec
    workers: int
    options: dict[str, Any]
    run_dir: Path | None = None
    max_resends: int = 2  # execution.max_resends: how often a shard lost with its worker is resent
    stored_options: dict[str, str] = field(default_factory=dict)  # ExecutionConfig.stored_options

    def create(self) -> Executor:
        """A fresh executor (only when there is work: commands that only read a run never get here)."""
        check_trusted(self.spec, self.options, self.stored_options, self.run_dir)
        return self.spec.factory(self.workers, {**self.options, "run_dir": self.run_dir})

    def max_in_flight(self, timeout: bool = False) -> int | None:
        """How many shards the dispatcher may have submitted at once (None: no limit)."""
        caps = [self.workers] if (timeout and self.spec.bounded) else []
        if self.spec.in_flight is not None:
            cap = self.spec.in_flight(self.workers, self.options)
            caps += [cap] if cap is not None else []
        return min(caps) if caps else None

    def is_worker_loss(self, exc: BaseException) -> bool:
        return isinstance(exc, self.spec.loss_types)

    def shutdown(self, executor: Executor, abandon: bool = False) -> None:
        if self.spec.shutdown is not None:
            self.spec.shutdown(executor, abandon)
        else:
            executor.shutdown(wait=not abandon, cancel_futures=True)


def register(name: str, module: str) -> None:
    """A backend module defining BACKEND_SPEC (or a "module:attr" reference to a BackendSpec)."""
    BACKENDS.register(name, module if ":" in module else f"{module}:BACKEND_SPEC")


def names() -> list[str]:
    return BACKENDS.names()


def get_backend(name: str) -> BackendSpec:
    return BACKENDS.get(name)


def check_execution(execution) -> BackendSpec:
    """Check `execution.executor` and `execution.options` before anything is written."""
    spec = get_backend(execution.executor)
    unknown = sorted(set(execution.options) - set(spec.options) | set(execution.options) & set(CONTEXT_KEYS))
    if unknown:
        allowed = ", ".join(sorted(spec.options)) or "none"
        raise ConfigError(f"execution.options.{unknown[0]}: unknown option for executor {execution.executor!r} "
                          f"(allowed: {allowed})")
    if spec.check_options is not None:
        spec.check_options(dict(execution.options))
    return spec


def untrusted_options(spec: BackendSpec, options: dict, stored_options: dict) -> list[str]:
    """The command-bearing options (spec.trusted_only) whose value is the one a run directory's stored
    config holds, i.e. that nobody gave in this invocation."""
    import json

    return [k for k in spec.trusted_only if k in options and k in (stored_options or {})
            and stored_options[k] == json.dumps(options[k], sort_keys=True, default=str)]


def check_trusted(spec: BackendSpec, options: dict, stored_options: dict, run_dir=None) -> None:
    """ConfigError (one line) when a command-bearing option would come from a run directory."""
    bad = untrusted_options(spec, options, stored_options)
    if bad:
        where = f"{run_dir}'s" if run_dir is not None else "the run directory's"
        raise ConfigError(f"execution.options.{bad[0]}: taken from {where} stored config, and it runs commands "
                          f"(executor {spec.name!r}); such options are used only from your own config or command "
                          "line: pass --config with the execution section to use (or --executor to run elsewhere)")


def make_backend(execution, run_dir: str | Path | None = None) -> Backend:
    return Backend(check_execution(execution), execution.n_workers, dict(execution.options),
                   Path(run_dir) if run_dir is not None else None,
                   max_resends=int(getattr(execution, "max_resends", 2)),
                   stored_options=dict(getattr(execution, "stored_options", {}) or {}))
