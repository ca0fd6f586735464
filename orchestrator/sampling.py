"""Task sampling and sharding: deterministic per (seed, iteration), so a resumed run samples the same tasks."""
from __future__ import annotations

import numpy as np

# Task ids are unique across a run: iteration * TASK_ID_STRIDE + index.
TASK_ID_STRIDE = 10_000_000
EVALUATION_ITERATION = 999  # held-out tasks get ids of their own


def iteration_seed(base_seed: int, iteration: int) -> int:
    return int(np.random.SeedSequence([int(base_seed), int(iteration)]).generate_state(1)[0])


def sample_tasks(task_space, n: int, base_seed: int, iteration: int) -> tuple[np.ndarray, np.ndarray]:
    """(task_ids [n], tau [n, m]) of one iteration: fresh tasks every GTL-0 iteration."""
    tau = task_space.sample(n, iteration_seed(base_seed, iteration))
    ids = iteration * TASK_ID_STRIDE + np.arange(n, dtype=np.int64)
    return ids, tau


def shard_slices(n: int, shard_size: int) -> list[slice]:
    return [slice(i, min(i + shard_size, n)) for i in range(0, n, shard_size)]
