"""Solve one task shard into one trajectory shard: what a cluster job runs.

A worker process builds each problem's NLP once (cached per process) and re-solves it for every
task. It writes its own Parquet + MCAP output and returns only small metadata, so the same function
runs under a local process pool, Dask or a Slurm array job. Re-running a finished shard reads the
existing output instead of recomputing; a corrupt output is moved aside (never silently lost).

What each task starts from is the solver backend's start ladder (problems/backends.py,
`Backend.solve_task`): a stored primal-dual iterate (full GTL re-solving its fixed tasks,
start='warm_iterate'), then the targets Z (guided tasks, start='warm'), then the cold guess
(start='cold_fallback' after a failure). A task shard with `keep_iterates` makes the worker write
its solves' iterates beside its output (storage/iterates.py) for the next iteration. A task shard
with `repair_iterations` (the evaluation's repairs and its rho = 0 control) skips the ladder: one
solve of the original NLP from Z, on that budget (start='repair'; -1: the solver's own, start='warm').

A problem with ``problem.multistart`` (problems/multistart.py) solves each task of an ORIGINAL
shard (no targets, no stored iterate, no repair) from k diverse starts, the earlier optima of this
shard as its neighbour starts, and keeps the best-cost optimum; the spread is in the scalars
``ms_*`` (NaN on rows solved otherwise), and a task that every start finds infeasible is kept with
outcome 'infeasible'.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, asdict
from pathlib import Path

import numpy as np

from gtl_pipeline.problems import multistart
from gtl_pipeline.problems.base import Problem, SolveResult
from gtl_pipeline.problems.registry import make_problem
from gtl_pipeline.problems.solver import Iterate, ProblemSolver
from storage import (ShardError, ShardFolder, ShardMeta, TrajectoryBatch, read_task_shard, read_trajectory_shard,
                     validate_task_batch, value_counts, write_mcap_shard, write_trajectory_outputs)
from storage.iterates import iterate_path, write_iterates

_SOLVERS: dict[str, tuple[Problem, ProblemSolver]] = {}


def solver_for(problem_config: dict) -> tuple[Problem, ProblemSolver, float]:
    """The per-process solver cache: the NLP is built once per worker, not once per task.

    Returns the build time the first time (0.0 afterwards), so reports add up to what was paid."""
    key = json.dumps(problem_config, sort_keys=True)
    if key in _SOLVERS:
        return (*_SOLVERS[key], 0.0)
    problem = make_problem(problem_config)
    _SOLVERS[key] = (problem, problem.build())
    return (*_SOLVERS[key], _SOLVERS[key][1].build_time_s)


@dataclass
class ShardReport:
    """What a worker sends back: small, JSON-able."""

    task_shard: str
    output: str
    rows: int
    counts: dict
    cpu_s: float
    wall_s: float
    build_s: float
    reused: bool = False
    # The first solve on a fresh worker (the one after its NLP build) pays loading the compiled code,
    # page faults and the linear solver's set-up: timed apart from the others (0.0: not a fresh worker).
    first_solve_s: float = 0.0
    later_solve_s: float = 0.0  # the shard's other solves, summed
    later_solves: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


def _iterate_of(tasks, i: int, solver: ProblemSolver) -> Iterate | None:
    """Row i's stored iterate as a warm start, or None (no columns, a NaN row or a size mismatch)."""
    if tasks.warm_w is None:
        return None
    w, lam_g, lam_x = tasks.warm_w[i], tasks.warm_lam_g[i], tasks.warm_lam_x[i]
    if w.shape != (solver.n_w,) or lam_g.shape != (solver.n_g,) or not (
            np.isfinite(w).all() and np.isfinite(lam_g).all() and np.isfinite(lam_x).all()):
        return None
    return Iterate(w, lam_g, lam_x)


def _write_iterates(out: Path, task_ids, results: list[SolveResult], solver: ProblemSolver) -> None:
    n = len(results)
    W, G, L = (np.full((n, d), np.nan) for d in (solver.n_w, solver.n_g, solver.n_w))
    for j, r in enumerate(results):
        if r.success and r.w is not None:
            W[j], G[j], L[j] = r.w, r.lam_g, r.lam_x
    write_iterates(iterate_path(out), task_ids, W, G, L)


def result_row(task_id: int, tau, res: SolveResult, Z_X=None, Z_T=None, lam_X=None, lam_T=None) -> dict:
    row = dict(task_id=int(task_id), tau=np.asarray(tau, float), X=res.X, U=res.U, T=res.T, status=res.status,
               outcome=res.outcome, start=res.start, iterations=res.iterations, solve_time_s=res.solve_time_s,
               wall_time_s=res.wall_time_s, cost=res.cost, guide_distance=res.guide_distance, extras=res.extras,
               scalars=res.scalars)
    if Z_X is not None:
        row.update(Z_X=Z_X, Z_T=Z_T)
    if lam_X is not None:
        row.update(lam_X=lam_X, lam_T=lam_T)
    return row


def _existing_output(out: Path, task_ids: np.ndarray) -> tuple[ShardMeta, TrajectoryBatch] | None:
    """A finished output for exactly these tasks, or None. A corrupt file is moved aside, not deleted."""
    if not out.exists():
        return None
    try:
        meta, batch = read_trajectory_shard(out)
    except ShardError:
        out.rename(out.with_name(f"{out.name}.corrupt-{int(time.time())}"))
        return None
    if np.array_equal(np.sort(batch.task_id), np.sort(task_ids)):
        return meta, batch
    raise ShardError(out, "exists but holds other tasks than its task shard; refusing to overwrite it")


def solve_shard(task_shard: str | os.PathLike, output: str | os.PathLike, problem_config: dict,
                warm_from_targets: bool = True, write_mcap: bool = True, progress=None) -> ShardReport:
    """Solve every task of `task_shard`, write `output` (.parquet) and its .mcap sibling."""
    t_wall, t_cpu = time.perf_counter(), time.process_time()
    task_shard, out = Path(task_shard), Path(output)
    tmeta, tasks = read_task_shard(task_shard)
    existing = _existing_output(out, tasks.task_id)
    if existing is not None:
        meta, batch = existing
        if write_mcap and not ShardFolder.mcap_path_of(out).exists():
            write_mcap_shard(ShardFolder.mcap_path_of(out), meta, batch)
        return ShardReport(str(task_shard), str(out), len(batch), value_counts(batch.outcome), 0.0,
                           time.perf_counter() - t_wall, 0.0, reused=True)
    problem, solver, build_s = solver_for(problem_config)
    if tmeta.param_names != problem.task_space.names:
        raise ShardError(task_shard, f"task parameters {tmeta.param_names} do not match problem "
                                     f"{problem.name}'s {problem.task_space.names}")
    validate_task_batch(tmeta, tasks, problem.task_space.low, problem.task_space.high, task_shard)
    ms_spec = multistart.parse((getattr(problem, "opts", None) or {}).get("multistart"))
    ms_names = multistart.scalar_names(ms_spec["k"], ms_spec["elastic"]) if ms_spec else []
    rows, results, solved = [], [], []
    first_s, later_s = 0.0, 0.0
    for i, task_id in enumerate(tasks.task_id):
        t_solve = time.perf_counter()
        pick = lambda a: None if a is None else a[i]  # noqa: E731
        Z_X, Z_T, lam_X, lam_T = pick(tasks.Z_X), pick(tasks.Z_T), pick(tasks.lam_X), pick(tasks.lam_T)
        iterate = _iterate_of(tasks, i, solver)
        if tmeta.repair_iterations and Z_X is not None:  # the original NLP once from Z (evaluation's repairs)
            repair = tmeta.repair_iterations > 0  # else the rho = 0 control: a solve from the prediction
            res = solver.solve(tasks.tau[i], x0=problem.guess_from_trajectory(tasks.tau[i], Z_X, Z_T),
                               max_iter=tmeta.repair_iterations if repair else solver.guided_max_iter,
                               start="repair" if repair else "warm")
        elif ms_spec and not (Z_X is not None and tmeta.rho > 0) and iterate is None:
            res, _ = multistart.solve_multistart(solver, tasks.tau[i], ms_spec, neighbours=solved)
        else:
            res = solver.solve_task(tasks.tau[i], Z_X, Z_T, lam_X, lam_T, tmeta.rho, tmeta.gamma, warm_from_targets,
                                    iterate=iterate)
        if i == 0 and build_s > 0:
            first_s = time.perf_counter() - t_solve
        else:
            later_s += time.perf_counter() - t_solve
        if ms_names:  # every row of such a problem has the spread columns (NaN: not multi-started)
            res.scalars = {**{n: float("nan") for n in ms_names}, **res.scalars}
        if res.outcome in ("solved", "acceptable") and np.isfinite(res.X).all():
            solved.append((np.asarray(tasks.tau[i], float), res.X, res.T))
        rows.append(result_row(task_id, tasks.tau[i], res, Z_X, Z_T, lam_X, lam_T))
        results.append(res)
        if progress is not None:
            progress(res.outcome)
    desc = problem.describe()
    desc["scalar_names"] = list(desc["scalar_names"]) + ms_names
    meta = ShardMeta(**desc, iteration=tmeta.iteration, rho=tmeta.rho, gamma=tmeta.gamma,
                     repair_iterations=tmeta.repair_iterations)
    batch = TrajectoryBatch.from_rows(meta, rows)
    out.parent.mkdir(parents=True, exist_ok=True)
    if tmeta.keep_iterates:  # before the shard: a recorded shard then has its iterates (a hint, not verified)
        _write_iterates(out, tasks.task_id, results, solver)
    write_trajectory_outputs(out, meta, batch, write_mcap=write_mcap)
    return ShardReport(str(task_shard), str(out), len(batch), value_counts(batch.outcome),
                       time.process_time() - t_cpu, time.perf_counter() - t_wall, build_s, first_solve_s=first_s,
                       later_solve_s=later_s, later_solves=len(tasks.task_id) - (1 if first_s else 0))
