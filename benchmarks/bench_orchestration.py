"""Benchmark (not a test): what the pipeline costs around the solver.

Prints (1) per-task orchestration overhead (sampling, task shards, process pool, Parquet + MCAP
writes, manifest) against the per-task solve time, and (2) the ratio of building the NLP once per
worker to building it for every task. Usage:
    python benchmarks/bench_orchestration.py [--config configs/swingup.yaml] [--tasks 400]
"""
from __future__ import annotations

import argparse
import tempfile
import time

from gtl_pipeline.config import load_config
from orchestrator.sampling import sample_tasks
from orchestrator.run import open_run
from orchestrator.solve import load_trajectories, solve_stage
from orchestrator.tasks import TaskSet, write_tasks


def orchestration_overhead(config, n_tasks: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        ctx = open_run(f"{tmp}/run", config, show_progress=False)
        cfg, problem = ctx.cfg, ctx.problem
        tasks = TaskSet(*sample_tasks(problem.task_space, n_tasks, cfg.gtl.seed, 0))
        shards = write_tasks(ctx, ctx.rd.shards_of(0, "tasks"), tasks, 0)
        reports = solve_stage(ctx, 0, shards)
        wall = time.perf_counter() - t0
        batch = load_trajectories(ctx, 0)
        workers = cfg.execution.n_workers
        solve_wall = float(batch.wall_time_s.sum())
        solve_cpu = float(batch.solve_time_s.sum())
        build = sum(r["build_s"] for r in reports)
        ideal = solve_wall / workers
        overhead = (wall - ideal) * workers / n_tasks
        print(f"[orchestration] {n_tasks} tasks, {len(shards)} shards of {cfg.gtl.shard_size}, {workers} workers")
        print(f"  pipeline wall {wall:.2f} s; solver wall {solve_wall:.2f} s (CPU {solve_cpu:.2f} s); "
              f"NLP builds {build:.2f} s in total")
        print(f"  per task: solve {solve_wall / n_tasks * 1e3:.1f} ms, orchestration overhead "
              f"{overhead * 1e3:.1f} ms (incl. worker start-up and NLP builds)")
        print(f"  overhead / solve ratio: {overhead / (solve_wall / n_tasks):.3f}")


def build_once_vs_per_task(config, n_tasks: int) -> None:
    cfg = load_config(config)
    problem = cfg.make_problem()
    taus = problem.task_space.sample(n_tasks, 123)
    t0 = time.perf_counter()
    solver = problem.build()
    for t in taus:
        solver.solve(t)
    once = time.perf_counter() - t0
    t0 = time.perf_counter()
    for t in taus:
        problem.build().solve(t)
    per_task = time.perf_counter() - t0
    print(f"[NLP build] {n_tasks} tasks in one process: build once {once:.2f} s, build per task {per_task:.2f} s "
          f"(one build {solver.build_time_s:.3f} s)")
    print(f"  ratio per-task-build / build-once: {per_task / once:.2f}x")


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default=None)
    ap.add_argument("--tasks", type=int, default=400)
    ap.add_argument("--build-tasks", type=int, default=30)
    args = ap.parse_args()
    orchestration_overhead(args.config, args.tasks)
    build_once_vs_per_task(args.config, args.build_tasks)
