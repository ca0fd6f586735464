"""The solve stage: task shards out to the run's executor backend, trajectory shards recorded as they land.

Idempotent: a finished shard (its checksum in the manifest) is skipped, a stale or corrupt one is
moved aside and recomputed; a finished shard whose MCAP side file is missing or corrupt gets it
rewritten from the verified Parquet shard (no re-solve). `pending_shards` is that check, shared by
`solve_stage` and `gtl submit` (orchestrator/submit.py), which leaves the solving to sbatch.
"""
from __future__ import annotations

from pathlib import Path

from orchestrator.dispatch import ShardJob, dispatch_shards
from storage import ShardFolder, TrajectoryBatch, read_shard_info, read_trajectory_shard, write_mcap_shard


def pending_shards(out: ShardFolder, task_shards: list) -> list[tuple[int, Path, Path]]:
    """(index, task shard, output) of the shards of `out` still to solve, their stale outputs moved aside."""
    out.folder.mkdir(parents=True, exist_ok=True)
    pending = []
    with out.run_dir.snapshot():  # one manifest read for the whole loop (not one per shard)
        for i, ts in enumerate(task_shards):
            if out.is_complete(i):
                if not out.mcap_is_complete(i):
                    _rewrite_mcap(out, i)
                continue
            out.prepare(i)
            out.prepare_mcap(i)
            pending.append((i, Path(ts), out.path(i)))
    return pending


def solve_stage(run, k: int, task_shards: list, out: ShardFolder | None = None, desc: str | None = None) -> list[dict]:
    """Solve task shards into `out` (default: iteration k's trajectories) on the run's backend."""
    out = out if out is not None else run.rd.shards_of(k, "trajectories")
    jobs = [ShardJob(i, str(ts), str(o), read_shard_info(ts)["rows"]) for i, ts, o in pending_shards(out, task_shards)]
    return dispatch_shards(run.backend, jobs, run.cfg.problem, None,
                           warm_from_targets=run.cfg.gtl.warm_start_from_targets,
                           show_progress=run.show_progress, desc=desc or f"iter {k} solve",
                           shard_timeout_s=run.cfg.execution.shard_timeout_s,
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


def load_trajectories(run, k: int, out: ShardFolder | None = None) -> TrajectoryBatch:
    """Iteration k's solutions (or those of `out`), every shard verified against the manifest."""
    return (out if out is not None else run.rd.shards_of(k, "trajectories")).read_trajectories()
