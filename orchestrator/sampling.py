"""Task sampling and sharding: deterministic per (seed, iteration), so a resumed run samples the same tasks."""
from __future__ import annotations

import numpy as np

# Task ids are unique across a run: iteration * TASK_ID_STRIDE + index.
TASK_ID_STRIDE = 10_000_000
EVALUATION_ITERATION = 999  # held-out test tasks get ids of their own
SWEEP_ITERATION = 997  # ... and the task sweeps of `gtl report`
VALIDATION_ITERATION = 998  # ... and so do the validation tasks that settings are chosen on


def iteration_seed(base_seed: int, iteration: int) -> int:
    return int(np.random.SeedSequence([int(base_seed), int(iteration)]).generate_state(1)[0])


def sample_tasks(task_space, n: int, base_seed: int, iteration: int) -> tuple[np.ndarray, np.ndarray]:
    """(task_ids [n], tau [n, m]) of one iteration: fresh tasks every GTL-0 iteration."""
    tau = task_space.sample(n, iteration_seed(base_seed, iteration))
    ids = iteration * TASK_ID_STRIDE + np.arange(n, dtype=np.int64)
    return ids, tau


def shard_slices(n: int, shard_size: int) -> list[slice]:
    return [slice(i, min(i + shard_size, n)) for i in range(0, n, shard_size)]


def central(task_space, fraction: float):
    """A task space restricted to the central `fraction` of each range (fraction 1: itself)."""
    if fraction >= 1.0:
        return task_space
    from dataclasses import replace

    params = []
    for prm in task_space.params:
        margin = 0.5 * (1.0 - fraction) * (prm.high - prm.low)
        params.append(replace(prm, low=prm.low + margin, high=prm.high - margin))
    return replace(task_space, params=tuple(params))
