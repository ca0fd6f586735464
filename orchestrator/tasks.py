"""Task sets and task shards: what an iteration solves, written as idempotent shards.

A stage knows nothing of GTL-0 or full GTL: a method (orchestrator/methods/) decides which tasks an
iteration solves, with which targets and multipliers; `write_tasks` shards them (skipping shards
already written identically) and `publish_targets` adds Z = W^k(tau) for the next iteration.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orchestrator.sampling import shard_slices
from storage import ShardFolder, TaskBatch, write_task_shard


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


def write_tasks(run, folder: ShardFolder, tasks: TaskSet, iteration: int, Z_X=None, Z_T=None,
                rho: float = 0.0) -> list:
    """Split tasks into shards of `folder` (skipping shards already written identically).

    `iteration` is the iteration that will solve them (targets for k+1 live in iteration k's folder)."""
    meta = run.meta(iteration, rho=rho, keep_iterates=tasks.keep_iterates)
    paths = []
    for i, sl in enumerate(shard_slices(len(tasks), run.cfg.gtl.shard_size)):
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


def publish_targets(run, k: int, tasks: TaskSet, rho: float) -> list:
    """Z = W^k(tau) for the tasks of iteration k+1, with their multipliers, into iteration k's targets."""
    from gtl_pipeline.training import load_checkpoint

    net, _ = load_checkpoint(run.rd.checkpoint(k))
    Z_X, Z_T = net.predict(tasks.tau)
    return write_tasks(run, run.rd.shards_of(k, "targets"), tasks, k + 1, Z_X=Z_X, Z_T=Z_T, rho=rho)


def task_shards_for(run, k: int) -> list:
    """The task shards iteration k solves (written or republished here when missing or corrupt)."""
    method = run.method
    if method.guided(k):
        return publish_targets(run, k - 1, method.tasks(run, k), method.rho(k))
    return write_tasks(run, run.rd.shards_of(k, "tasks"), method.tasks(run, k), k)
