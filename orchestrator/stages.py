"""Stages: plain functions over a run directory (write tasks, solve, train, publish targets).

A stage knows nothing of GTL-0 or full GTL: a method (orchestrator/methods/) decides which tasks an
iteration solves, with which targets and multipliers, and what the trainer fits; the stages carry
that out. Every stage is idempotent: a finished shard (its checksum in the manifest) is skipped, a
stale or corrupt one is moved aside and recomputed, so re-running a stage repairs what was lost.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np

from gtl_pipeline.config import (ExecutionConfig, RunConfig, build_dataclass, config_to_yaml, load_config,
                                 parse_config)
from orchestrator.dispatch import ShardJob, dispatch_shards
from orchestrator.executors import check_execution, make_backend
from orchestrator.sampling import shard_slices
from storage import (RunDir, ShardFolder, ShardMeta, TaskBatch, TrajectoryBatch, read_shard_info,
                     read_trajectory_shard, write_mcap_shard, write_task_shard)
from storage.atomic import atomic_write_bytes


class StageError(Exception):
    """A stage cannot go on, for a reason the user can act on (the CLI prints it as one line)."""


class NotEnoughSolvesError(StageError):
    """Too few successful solves to fit a network on."""


@dataclass
class TaskSet:
    """The tasks one iteration solves: ids, tau and (full GTL) the multipliers they carry, the
    previous primal-dual iterate to start from (`warm`: dict of warm_w/warm_lam_g/warm_lam_x, see
    storage.TaskBatch) and whether their solves keep iterates for the next iteration."""

    task_ids: np.ndarray
    tau: np.ndarray
    lam_X: np.ndarray | None = None
    lam_T: np.ndarray | None = None
    warm: dict | None = None
    keep_iterates: bool = False

    def __len__(self) -> int:
        return len(self.task_ids)


@dataclass
class Context:
    """What every stage needs: the run directory, its config, the problem and its bundle."""

    rd: RunDir
    cfg: RunConfig
    problem: Any
    bundle: Any
    show_progress: bool = True
    cache: dict = field(default_factory=dict)

    def meta(self, iteration: int, rho: float = 0.0, keep_iterates: bool = False) -> ShardMeta:
        return ShardMeta(**self.problem.describe(), iteration=iteration, rho=rho, gamma=self.cfg.gtl.gamma,
                         keep_iterates=keep_iterates)


def check_run_config(cfg: RunConfig) -> None:
    """Everything that needs a registry lookup (method, executor), before anything is written."""
    from orchestrator.methods import get_method

    get_method(cfg)
    check_execution(cfg.execution)


@contextlib.contextmanager
def exclusive_run(run_dir: str | os.PathLike, config_path: str | os.PathLike | None = None,
                  overrides: dict | None = None) -> Iterator[RunDir]:
    """Hold the run's exclusive lock (RunDir.exclusive) for a command that writes into the run; a
    second command on it refuses at once. A new run's config is validated first, so a bad config
    leaves no run folder behind."""
    rd = RunDir(run_dir)
    if not rd.exists():
        check_run_config(load_config(config_path, overrides))
    with rd.exclusive():
        yield rd


def open_run(run_dir: str | os.PathLike, config_path: str | os.PathLike | None = None,
             show_progress: bool = True, execution: dict | None = None) -> Context:
    """Create a run from a config, or resume one. A resumed run keeps its own config snapshot;
    passing a different config for an existing run is an error (the run's meaning would change).

    Where a run executes does not change what it computes: a given config that differs only in its
    `execution` section is used for this invocation's execution, and `execution` (fields of that
    section, e.g. {"executor": "dask", "options": {"scheduler": ...}}) overrides it for this
    invocation; neither changes the stored snapshot."""
    rd = RunDir(run_dir)
    if rd.exists():
        cfg = parse_config(rd.config(), str(rd.root / "config.yaml"))
        if config_path is not None:
            given = load_config(config_path)
            # raises RunDirError naming the differing keys
            rd.create(_with_stored_execution(given.raw, rd.config()), config_to_yaml(given))
            cfg = dataclasses.replace(cfg, execution=given.execution)
        if config_path is not None or execution:
            cfg = with_execution(cfg, execution)
            check_execution(cfg.execution)  # the stored one was checked when the run was created
    else:
        cfg = with_execution(load_config(config_path), execution)
        check_run_config(cfg)
        rd.create(cfg.raw, config_to_yaml(cfg))
    return Context(rd, cfg, cfg.make_problem(), cfg.bundle, show_progress)


def _with_stored_execution(raw: dict, stored: dict) -> dict:
    """`raw` with the stored run's execution section: execution is not part of a run's meaning."""
    out = {k: v for k, v in raw.items() if k != "execution"}
    if "execution" in stored:
        out["execution"] = stored["execution"]
    return out


def with_execution(cfg: RunConfig, overrides: dict | None) -> RunConfig:
    """`cfg` executed differently for one invocation (cfg.raw, the stored snapshot, is unchanged).

    Switching to another executor drops the old executor's options (they are that backend's)."""
    if not overrides:
        return cfg
    fields = {f.name: getattr(cfg.execution, f.name) for f in dataclasses.fields(cfg.execution)}
    overrides = dict(overrides)
    options = overrides.pop("options", None) or {}
    if overrides.get("executor", cfg.execution.executor) != cfg.execution.executor:
        fields["options"] = {}
    fields["options"] = {**fields["options"], **options}
    fields.update(overrides)
    return dataclasses.replace(cfg, execution=build_dataclass(ExecutionConfig, fields, "execution"))


# ---------------------------------------------------------------------------------------- tasks
def write_tasks(ctx: Context, folder: ShardFolder, tasks: TaskSet, iteration: int, Z_X=None, Z_T=None,
                rho: float = 0.0) -> list:
    """Split tasks into shards of `folder` (skipping shards already written identically).

    `iteration` is the iteration that will solve them (targets for k+1 live in iteration k's folder)."""
    meta = ctx.meta(iteration, rho=rho, keep_iterates=tasks.keep_iterates)
    paths = []
    for i, sl in enumerate(shard_slices(len(tasks), ctx.cfg.gtl.shard_size)):
        path = folder.path(i)
        pick = (lambda a: None if a is None else a[sl])  # noqa: E731
        warm = {k: v[sl] for k, v in (tasks.warm or {}).items()}
        batch = TaskBatch(task_id=tasks.task_ids[sl], iteration=iteration, tau=tasks.tau[sl],
                          Z_X=pick(Z_X), Z_T=pick(Z_T), lam_X=pick(tasks.lam_X), lam_T=pick(tasks.lam_T), **warm)
        if folder.prepare(i):
            write_task_shard(path, meta, batch)
            folder.record(path, len(batch))
        paths.append(path)
    return paths


def publish_targets(ctx: Context, k: int, tasks: TaskSet, rho: float) -> list:
    """Z = W^k(tau) for the tasks of iteration k+1, with their multipliers, into iteration k's targets."""
    from gtl_pipeline.training import load_checkpoint

    net, _ = load_checkpoint(ctx.rd.checkpoint(k))
    Z_X, Z_T = net.predict(tasks.tau)
    return write_tasks(ctx, ctx.rd.shards_of(k, "targets"), tasks, k + 1, Z_X=Z_X, Z_T=Z_T, rho=rho)


# ---------------------------------------------------------------------------------------- solve
def solve_stage(ctx: Context, k: int, task_shards: list, out: ShardFolder | None = None,
                desc: str | None = None) -> list[dict]:
    """Solve task shards into `out` (default: iteration k's trajectories), skipping finished shards.

    A finished shard whose MCAP side file is missing or corrupt gets it rewritten from the verified
    Parquet shard (no re-solve)."""
    out = out if out is not None else ctx.rd.shards_of(k, "trajectories")
    out.folder.mkdir(parents=True, exist_ok=True)
    jobs = []
    with out.run_dir.snapshot():  # one manifest read for the whole loop (not one per shard)
        for i, ts in enumerate(task_shards):
            if out.is_complete(i):
                if not out.mcap_is_complete(i):
                    _rewrite_mcap(out, i)
                continue
            out.prepare(i)
            out.prepare_mcap(i)
            jobs.append(ShardJob(i, str(ts), str(out.path(i)), read_shard_info(ts)["rows"]))  # footer only

    return dispatch_shards(make_backend(ctx.cfg.execution, run_dir=ctx.rd.root), jobs, ctx.cfg.problem, None,
                           warm_from_targets=ctx.cfg.gtl.warm_start_from_targets,
                           show_progress=ctx.show_progress, desc=desc or f"iter {k} solve",
                           shard_timeout_s=ctx.cfg.execution.shard_timeout_s,
                           on_done_many=lambda landed: record_solved(out, [rep for _, rep in landed]))


def record_solved(out: ShardFolder, reports: list[dict]) -> None:
    """Record solved shards (Parquet + MCAP, with the worker's counts and times) in one manifest update."""
    items = []
    for rep in reports:
        extra = {"counts": rep["counts"], "cpu_s": rep["cpu_s"], "wall_s": rep["wall_s"]}
        items += [(out.iteration, out.kind, rep["output"], rep["rows"], extra),
                  (out.iteration, "mcap", ShardFolder.mcap_path_of(rep["output"]), rep["rows"], None)]
    out.run_dir.record_shards(items)


def _rewrite_mcap(out: ShardFolder, i: int) -> None:
    out.run_dir.verify(out.path(i))
    meta, batch = read_trajectory_shard(out.path(i))
    out.prepare_mcap(i)
    write_mcap_shard(out.mcap_path(i), meta, batch)
    out.record_mcap(out.path(i), len(batch))


def load_trajectories(ctx: Context, k: int, out: ShardFolder | None = None) -> TrajectoryBatch:
    """Iteration k's solutions (or those of `out`), every shard verified against the manifest."""
    return (out if out is not None else ctx.rd.shards_of(k, "trajectories")).read_trajectories()


# ---------------------------------------------------------------------------------------- train
def set_torch_threads(cfg: RunConfig) -> None:
    import torch

    # The solvers are idle while training: let torch use every core.
    torch.set_num_threads(os.cpu_count() or 1)


def fit_targets(batches: list[TrajectoryBatch], gamma: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(tau, X + Lambda_X, T + Lambda_T) of the successful solves of several batches, and the failure count.

    The stored lam_T is in the guided penalty's units (gamma Lambda_T, see problems/solver.py), hence /gamma."""
    tau, X, T, n_failed = [], [], [], 0
    for data in batches:
        ok = data.outcome != "failed"
        n_failed += int((~ok).sum())
        lam_X = data.lam_X[ok] if data.lam_X is not None else 0.0  # full GTL: fit the shifted solutions
        lam_T = data.lam_T[ok] / gamma if data.lam_T is not None else 0.0
        tau.append(data.tau[ok])
        X.append(data.X[ok] + lam_X)
        T.append(data.T[ok] + lam_T)
    return np.concatenate(tau), np.concatenate(X), np.concatenate(T), n_failed


def training_norm(ctx: Context) -> dict:
    """What train() needs of the problem: the metric's channels (model selection) and the channel
    weights of the guided penalty D (the loss: one norm for the fit and ADMM's penalty)."""
    return {"error_channels": ctx.bundle.error_indices(ctx.problem),
            "channel_weights": ctx.problem.channel_weights()}


def train_stage(ctx: Context, k: int, iterations: list[int], init_from: int | None = None, validation=None) -> dict:
    """Fit W^k on the successful solves of `iterations`, starting from W^{init_from} (or from scratch);
    `validation` (tau, X, T): the set that selects the model (None: a hold-out of the training data)."""
    from gtl_pipeline.training import load_checkpoint, save_checkpoint, train

    set_torch_threads(ctx.cfg)
    tau, X, T, n_failed = fit_targets([load_trajectories(ctx, j) for j in iterations], ctx.cfg.gtl.gamma)
    if len(tau) < 2:
        raise NotEnoughSolvesError(f"iteration {k}: only {len(tau)} successful solves (of {len(tau) + n_failed}) in "
                                   f"iterations {list(iterations)}; nothing to train on (check the problem options)")
    init_state = None
    if init_from is not None:
        init_state = load_checkpoint(ctx.rd.checkpoint(init_from))[0].state_dict()
    bar, plain = None, {"last": time.perf_counter()}
    shown = ("train_loss", "val_loss", "val_metric_median")
    if ctx.show_progress and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=None, desc=f"iter {k} train", unit="step", dynamic_ncols=True)

    def progress(info: dict):
        if bar is not None:
            bar.total = info["steps_total"]
            bar.update(info["step"] - bar.n)
            bar.set_postfix({key: f"{info[key]:.3g}" for key in shown if info.get(key) is not None})
        elif ctx.show_progress and (time.perf_counter() - plain["last"] >= 5.0 or info["step"] == info["steps_total"]):
            plain["last"] = time.perf_counter()  # a cluster log: one plain line every few seconds
            vals = ", ".join(f"{key} {info[key]:.3g}" for key in shown if info.get(key) is not None)
            print(f"iter {k} train: step {info['step']}/{info['steps_total']} ({vals})", file=sys.stderr, flush=True)

    result = train(tau, X, T, ctx.cfg.training, ctx.cfg.network, init_state=init_state, progress=progress,
                   validation=validation, **training_norm(ctx))
    if bar is not None:
        bar.close()
    summary = {"iteration": k, "n_train": result.n_train, "n_val": result.n_val, "best_epoch": result.best_epoch,
               "best_step": result.best_step, "steps_run": result.steps_run, "selected_by": result.selected_by,
               "best_val_metric": result.best_val_metric, "best_train_metric": result.best_train_metric,
               "train_samples_per_s": float(result.train_samples_per_s),
               "best_val_loss": float(result.best_val_loss), "wall_time_s": float(result.wall_time_s),
               "n_failed_excluded": n_failed, "warm_start": init_state is not None,
               "trained_on_iterations": list(iterations)}
    path = ctx.rd.checkpoint_path(k)
    ctx.rd.prepare_shard(k, "checkpoint", path)
    save_checkpoint(path, result.net, {"problem": ctx.problem.name, "state_names": ctx.problem.state_names,
                                       "param_names": ctx.problem.task_space.names, "iteration": k,
                                       # the task ranges trained on: `gtl predict` refuses tasks outside them
                                       "param_low": [float(v) for v in ctx.problem.task_space.low],
                                       "param_high": [float(v) for v in ctx.problem.task_space.high],
                                       "training": summary})
    ctx.rd.record_shard(k, "checkpoint", path, len(tau))
    atomic_write_bytes(ctx.rd.training_path(k), json.dumps({**summary, "history": result.history}, indent=1).encode())
    return summary


def guidance_stats(batch: TrajectoryBatch, cost_scale: float, rho: float) -> dict:
    """rho * D / (J / J0): how hard the guidance pulls against optimality (median over solved tasks)."""
    ok = (batch.outcome != "failed") & np.isfinite(batch.guide_distance)
    if not ok.any() or rho == 0:
        return {}
    ratio = rho * batch.guide_distance[ok] / (batch.cost[ok] / cost_scale)
    return {"rho": rho, "median_rho_D_over_J": float(np.median(ratio)), "p90_rho_D_over_J": float(np.percentile(ratio, 90)),
            "median_D": float(np.median(batch.guide_distance[ok]))}


def counts(values) -> dict[str, int]:
    vals, cnt = np.unique(np.asarray(values, dtype=str), return_counts=True)
    return {str(v): int(c) for v, c in zip(vals, cnt)}
