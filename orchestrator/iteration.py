"""One iteration of a run: the method plans, the stages solve, train and publish the next targets.

Iteration k: (1) the task shards of k (fresh tasks, or the targets W^{k-1} published for k);
(2) solve them; (3) fit W^k on what the method says; (4) publish Z = W^k(tau) for the tasks of k+1
when the method guides the next iteration. Every stage resumes, and before a new iteration starts
the finished ones are re-verified: a corrupt shard is moved aside and recomputed from its inputs.

`next_iteration` and `run_iterations` take an open `Run` (orchestrator/run.py) whose lock the
caller holds (`locked_run`): several iterations run under one lock and one parse of the config.
`run_iteration` and `run` are the same from a run directory's path.
"""
from __future__ import annotations

import time

from orchestrator.methods.base import RunComplete
from orchestrator.run import Run, locked_run
from orchestrator.solve import load_trajectories, solve_stage
from orchestrator.stats import guidance_stats
from orchestrator.tasks import publish_targets, task_shards_for
from orchestrator.train import train_stage
from storage import RunDirError, value_counts


def repair(run: Run) -> None:
    """Re-verify every finished iteration's shards; recompute what is corrupt or missing.

    Tasks and targets are deterministic (seeded sampling, a fixed W^k), solves are redone: the
    repaired shard is recorded under a new checksum, the bad file is kept as `*.stale-<time>`."""
    method = run.method
    for j in run.rd.completed_iterations():
        solve_stage(run, j, task_shards_for(run, j), desc=f"iter {j} repair")
        if method.guided(j + 1) and run.rd.iteration_state(j + 1) is None and not method.should_stop(run, j):
            publish_targets(run, j, method.tasks(run, j + 1), method.rho(j + 1))


def next_iteration(run: Run) -> dict:
    """Run the next iteration of the run. Returns a summary; RunComplete when the method has stopped."""
    method, rd = run.method, run.rd
    k = rd.next_iteration()
    if k > 0 and method.should_stop(run, k - 1):
        raise RunComplete(f"{rd.root}: the run is complete ({method.name} stopped after iteration {k - 1}; "
                          f"gtl.max_iterations = {run.cfg.gtl.max_iterations})")
    repair(run)
    t0 = time.perf_counter()
    rd.set_iteration_state(k, "solving", method=method.name)
    reports = solve_stage(run, k, task_shards_for(run, k))
    t_solve = time.perf_counter() - t0
    data = load_trajectories(run, k)
    expected = method.tasks(run, k).task_ids
    missing = sorted(set(expected.tolist()) - set(data.task_id.tolist()))
    if missing or len(data) != len(expected):
        raise RunDirError(f"iteration {k}: {len(data)} solutions for {len(expected)} tasks ({len(missing)} task ids "
                          f"missing, e.g. {missing[:3]}); re-run to solve the rest")
    outcomes, starts = value_counts(data.outcome), value_counts(data.start)
    guide = guidance_stats(data, run.problem.cost_scale, method.rho(k))
    rd.set_iteration_state(k, "training", counts=outcomes, starts=starts, guidance=guide, solve_wall_s=t_solve)
    train_summary = train_stage(run, k, method.training_iterations(k), method.init_from(k),
                                validation=method.validation_set(run))
    t_train = time.perf_counter() - t0 - t_solve
    stop = method.should_stop(run, k)
    if not stop and method.guided(k + 1):
        publish_targets(run, k, method.tasks(run, k + 1), method.rho(k + 1))
    total = time.perf_counter() - t0
    extra = method.summary(run, k)
    rd.set_iteration_state(k, "done", train=train_summary, train_wall_s=t_train, wall_s=total, stop=stop,
                           method_summary=extra)
    return {"iteration": k, "method": method.name, "label": method.label(k), "counts": outcomes, "starts": starts,
            "guidance": guide, "train": train_summary, "solve_wall_s": t_solve, "train_wall_s": t_train,
            "wall_s": total, "run_dir": str(rd.root), "new_shards": len(reports), "stop": stop, **extra}


def run_iterations(run: Run, iterations: int = 1):
    """Up to `iterations` more iterations, yielding each summary as it finishes; stops early
    (without error) when the method says so."""
    for _ in range(iterations):
        summary = next_iteration(run)
        yield summary
        if summary["stop"]:
            break


def run_iteration(run_dir, config_path=None, show_progress: bool = True, execution: dict | None = None) -> dict:
    """The next iteration of the run in `run_dir` (created from `config_path` if needed), under its lock."""
    with locked_run(run_dir, config_path, show_progress, execution) as run:
        return next_iteration(run)


def run(run_dir, config_path=None, iterations: int = 1, show_progress: bool = True,
        execution: dict | None = None) -> list[dict]:
    """Up to `iterations` more iterations under one lock (nobody slips in between) and one Run."""
    with locked_run(run_dir, config_path, show_progress, execution) as r:
        return list(run_iterations(r, iterations))
