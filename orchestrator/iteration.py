"""One iteration of a run: the method plans, the stages solve, train and publish the next targets.

Iteration k: (1) the task shards of k (fresh tasks, or the targets W^{k-1} published for k);
(2) solve them; (3) fit W^k on what the method says; (4) publish Z = W^k(tau) for the tasks of k+1
when the method guides the next iteration. Every stage resumes, and before a new iteration starts
the finished ones are re-verified: a corrupt shard is moved aside and recomputed from its inputs.
"""
from __future__ import annotations

import os
import time

from orchestrator.methods import get_method
from orchestrator.methods.base import Method, RunComplete
from orchestrator.stages import (Context, counts, exclusive_run, guidance_stats, load_trajectories, open_run,
                                 publish_targets, solve_stage, train_stage, write_tasks)
from storage import RunDirError


def task_shards_for(ctx: Context, method: Method, k: int) -> list:
    """The task shards iteration k solves (written or republished here when missing or corrupt)."""
    if method.guided(k):
        return publish_targets(ctx, k - 1, method.tasks(ctx, k), method.rho(k))
    return write_tasks(ctx, ctx.rd.shards_of(k, "tasks"), method.tasks(ctx, k), k)


def repair(ctx: Context, method: Method) -> None:
    """Re-verify every finished iteration's shards; recompute what is corrupt or missing.

    Tasks and targets are deterministic (seeded sampling, a fixed W^k), solves are redone: the
    repaired shard is recorded under a new checksum, the bad file is kept as `*.stale-<time>`."""
    for j in ctx.rd.completed_iterations():
        solve_stage(ctx, j, task_shards_for(ctx, method, j), desc=f"iter {j} repair")
        if method.guided(j + 1) and ctx.rd.iteration_state(j + 1) is None and not method.should_stop(ctx, j):
            publish_targets(ctx, j, method.tasks(ctx, j + 1), method.rho(j + 1))


def run_iteration(run_dir: str | os.PathLike, config_path=None, show_progress: bool = True,
                  execution: dict | None = None) -> dict:
    """Run the next iteration of the run (creating the run first if needed). Returns a summary.

    Holds the run lock throughout: a second command on the same run refuses (RunLockedError)."""
    with exclusive_run(run_dir, config_path):
        return _next_iteration(run_dir, config_path, show_progress, execution)


def _next_iteration(run_dir: str | os.PathLike, config_path=None, show_progress: bool = True,
                    execution: dict | None = None) -> dict:
    ctx = open_run(run_dir, config_path, show_progress, execution=execution)
    method = get_method(ctx.cfg)
    k = ctx.rd.next_iteration()
    if k > 0 and method.should_stop(ctx, k - 1):
        raise RunComplete(f"{ctx.rd.root}: the run is complete ({method.name} stopped after iteration {k - 1}; "
                          f"gtl.max_iterations = {ctx.cfg.gtl.max_iterations})")
    repair(ctx, method)
    t0 = time.perf_counter()
    ctx.rd.set_iteration_state(k, "solving", method=method.name)
    reports = solve_stage(ctx, k, task_shards_for(ctx, method, k))
    t_solve = time.perf_counter() - t0
    data = load_trajectories(ctx, k)
    expected = method.tasks(ctx, k).task_ids
    missing = sorted(set(expected.tolist()) - set(data.task_id.tolist()))
    if missing or len(data) != len(expected):
        raise RunDirError(f"iteration {k}: {len(data)} solutions for {len(expected)} tasks ({len(missing)} task ids "
                          f"missing, e.g. {missing[:3]}); re-run to solve the rest")
    outcomes, starts = counts(data.outcome), counts(data.start)
    guide = guidance_stats(data, ctx.problem.cost_scale, method.rho(k))
    ctx.rd.set_iteration_state(k, "training", counts=outcomes, starts=starts, guidance=guide, solve_wall_s=t_solve)
    train_summary = train_stage(ctx, k, method.training_iterations(k), method.init_from(k),
                                validation=method.validation_set(ctx))
    t_train = time.perf_counter() - t0 - t_solve
    stop = method.should_stop(ctx, k)
    if not stop and method.guided(k + 1):
        publish_targets(ctx, k, method.tasks(ctx, k + 1), method.rho(k + 1))
    total = time.perf_counter() - t0
    extra = method.summary(ctx, k)
    ctx.rd.set_iteration_state(k, "done", train=train_summary, train_wall_s=t_train, wall_s=total, stop=stop,
                               method_summary=extra)
    return {"iteration": k, "method": method.name, "label": method.label(k), "counts": outcomes, "starts": starts,
            "guidance": guide, "train": train_summary, "solve_wall_s": t_solve, "train_wall_s": t_train,
            "wall_s": total, "run_dir": str(ctx.rd.root), "new_shards": len(reports), "stop": stop, **extra}


def run(run_dir, config_path=None, iterations: int = 1, show_progress: bool = True,
        execution: dict | None = None) -> list[dict]:
    """Up to `iterations` more iterations; stops early (without error) when the method says so."""
    out = []
    with exclusive_run(run_dir, config_path):  # one lock for all of them: nobody slips in between
        for i in range(iterations):
            out.append(run_iteration(run_dir, config_path if i == 0 else None, show_progress, execution))
            if out[-1]["stop"]:
                break
    return out
