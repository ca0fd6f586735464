"""The run a command works on: validated once, then immutable.

`open_run` (or `locked_run`, which also holds the run's lock) parses the config once, builds the
problem, its bundle, the method and the executor backend once (a Dask scheduler is probed here,
once per command), and returns a frozen `Run`. Every stage and command takes that Run. Execution
overrides (`--executor`, `--scheduler`, ...) give a new Run (`Run.with_execution`, a
dataclasses.replace), never a re-parse; where a run executes does not change what it computes, so
the stored snapshot keeps its own execution section.

A new run's config is validated before anything is written: a bad config leaves no folder behind.
"""
from __future__ import annotations

import contextlib
import dataclasses
import os
from dataclasses import dataclass, field
from typing import Any, Iterator

from gtl_pipeline.config import ExecutionConfig, RunConfig, build_dataclass, config_to_yaml, load_config, parse_config
from orchestrator.executors import Backend, make_backend
from orchestrator.methods import Method, get_method
from storage import RunDir, ShardMeta


@dataclass(frozen=True)
class Run:
    """One run, checked: its directory, config, problem, bundle, method and executor backend.

    `backend` is None for a Run opened to read only (`solves=False`: no scheduler is contacted).
    `cache` holds what a method derives from the run's files during one command (full GTL's
    multipliers); the Run itself never changes."""

    rd: RunDir
    cfg: RunConfig
    problem: Any
    bundle: Any
    method: Method
    backend: Backend | None
    show_progress: bool = True
    cache: dict = field(default_factory=dict, compare=False, repr=False)

    def meta(self, iteration: int, rho: float = 0.0, keep_iterates: bool = False) -> ShardMeta:
        return ShardMeta(**self.problem.describe(), iteration=iteration, rho=rho, gamma=self.cfg.gtl.gamma,
                         keep_iterates=keep_iterates)

    def with_execution(self, overrides: dict | None) -> "Run":
        """This run executed differently (the overrides of `with_execution`), checked once more."""
        if not overrides:
            return self
        cfg = with_execution(self.cfg, overrides)
        return dataclasses.replace(self, cfg=cfg, backend=make_backend(cfg.execution, run_dir=self.rd.root))


def check_run_config(cfg: RunConfig) -> None:
    """What a registry lookup checks (method, executor and its options), for a config alone."""
    get_method(cfg)
    make_backend(cfg.execution)


def _assemble(rd: RunDir, cfg: RunConfig, execution: dict | None, show_progress: bool, solves: bool) -> Run:
    """Everything a registry lookup checks (method, executor), before anything is written."""
    cfg = with_execution(cfg, execution)
    backend = make_backend(cfg.execution, run_dir=rd.root) if solves else None
    return Run(rd, cfg, cfg.make_problem(), cfg.bundle, get_method(cfg), backend, show_progress)


def _record_config(rd: RunDir, given: RunConfig) -> None:
    """Create the run from `given`, or check that `given` means the existing run (RunDirError naming
    the differing keys; the execution section may differ: it is not part of a run's meaning)."""
    raw = _with_stored_execution(given.raw, rd.config()) if rd.exists() else given.raw
    rd.create(raw, config_to_yaml(given))


def _given_config(rd: RunDir, config_path, create: bool, config: RunConfig | None = None) -> RunConfig | None:
    if config is not None:
        return config
    if config_path is None and rd.exists():
        return None
    if not create and not rd.exists():
        rd.load()  # RunDirError: says how to create a run
    return load_config(config_path)


def open_run(run_dir: str | os.PathLike, config_path: str | os.PathLike | None = None, show_progress: bool = True,
             execution: dict | None = None, solves: bool = True, create: bool = True,
             config: RunConfig | None = None) -> Run:
    """Create a run from a config, or open an existing one (without its lock: `locked_run` for
    commands that write). An existing run keeps its own config snapshot; a given config that differs
    in anything but its execution section is an error (the run's meaning would change). `create`:
    False refuses a folder that is not a run yet (RunDirError saying how to create one). `config`:
    an already parsed config instead of `config_path` (`gtl solve` sets its task count on it)."""
    rd = RunDir(run_dir)
    given = _given_config(rd, config_path, create, config)
    if given is None:
        return _assemble(rd, parse_config(rd.config(), str(rd.config_file)), execution, show_progress, solves)
    run = _assemble(rd, given, execution, show_progress, solves)
    _record_config(rd, given)
    return run


@contextlib.contextmanager
def locked_run(run_dir: str | os.PathLike, config_path: str | os.PathLike | None = None, show_progress: bool = True,
               execution: dict | None = None, solves: bool = True, create: bool = True,
               config: RunConfig | None = None) -> Iterator[Run]:
    """`open_run` under the run's exclusive lock (RunDir.exclusive), held until the block ends: a
    second command on the same run refuses at once. A given config is parsed and checked before
    the lock is taken, so a bad config leaves no run folder behind."""
    rd = RunDir(run_dir)
    given = _given_config(rd, config_path, create, config)
    run = _assemble(rd, given, execution, show_progress, solves) if given is not None else None
    with rd.exclusive():
        if given is not None:
            _record_config(rd, given)
        else:
            run = _assemble(rd, parse_config(rd.config(), str(rd.config_file)), execution, show_progress, solves)
        yield run


def _with_stored_execution(raw: dict, stored: dict) -> dict:
    """`raw` with the stored run's execution section: execution is not part of a run's meaning."""
    out = {k: v for k, v in raw.items() if k != "execution"}
    if "execution" in stored:
        out["execution"] = stored["execution"]
    return out


def with_execution(cfg: RunConfig, overrides: dict | None) -> RunConfig:
    """`cfg` executed differently for one invocation (cfg.raw, the stored snapshot, is unchanged).

    Switching to another executor drops the old executor's options (they are that backend's); an
    option given here is the user's, whatever a stored config said (it leaves `stored_options`)."""
    if not overrides:
        return cfg
    fields = {f.name: getattr(cfg.execution, f.name) for f in dataclasses.fields(cfg.execution)}
    overrides = dict(overrides)
    options = overrides.pop("options", None) or {}
    if overrides.get("executor", cfg.execution.executor) != cfg.execution.executor:
        fields["options"] = {}
    fields["options"] = {**fields["options"], **options}
    fields["stored_options"] = {k: v for k, v in fields["stored_options"].items() if k not in options}
    fields.update(overrides)
    return dataclasses.replace(cfg, execution=build_dataclass(ExecutionConfig, fields, "execution"))
