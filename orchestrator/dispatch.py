"""Send shard jobs to an executor; hand each finished shard to the caller as it lands.

The caller (a stage) records each shard in the manifest from `on_done`, so a crash later loses
nothing already computed. A worker that dies (killed, out of memory) is reported by the backend as a
worker loss: the shards it took down are resent once on a fresh executor; shards that still fail are
reported by name, after all others landed.
"""
from __future__ import annotations

from collections import Counter
from concurrent.futures import as_completed
from dataclasses import dataclass
from typing import Callable

from tqdm import tqdm

from orchestrator.executors import Backend
from workers.solve_shard import solve_shard


@dataclass(frozen=True)
class ShardJob:
    index: int
    task_shard: str
    output: str
    rows: int


class DispatchError(RuntimeError):
    """Some shards could not be solved; the others are recorded."""


def dispatch_shards(backend: Backend, jobs: list[ShardJob], problem_config: dict,
                    on_done: Callable[[ShardJob, dict], None], warm_from_targets: bool = True,
                    retries: int = 1, show_progress: bool = True, desc: str = "solve") -> list[dict]:
    """Solve `jobs` on `backend`; `on_done(job, report)` runs in this process for every finished shard."""
    counts: Counter = Counter()
    reports: list[dict] = []
    total = sum(j.rows for j in jobs)
    bar = tqdm(total=total, desc=desc, unit="task", disable=not show_progress or not jobs, dynamic_ncols=True)
    pending = list(jobs)
    errors: dict[int, str] = {}
    for _attempt in range(retries + 1):
        if not pending:
            break
        lost: list[ShardJob] = []
        executor = backend.create()
        try:
            futures = {executor.submit(solve_shard, j.task_shard, j.output, problem_config, warm_from_targets): j
                       for j in pending}
            for fut in as_completed(futures):
                job = futures[fut]
                try:
                    rep = fut.result().to_dict()
                except Exception as exc:  # noqa: BLE001 - one bad shard must not lose the others
                    if backend.is_worker_loss(exc):
                        lost.append(job)
                        errors[job.index] = f"worker lost: {type(exc).__name__}: {exc}"
                    else:
                        errors[job.index] = f"{type(exc).__name__}: {exc}"
                    continue
                errors.pop(job.index, None)
                on_done(job, rep)
                reports.append(rep)
                counts.update(rep["counts"])
                bar.update(rep["rows"])
                bar.set_postfix({k: counts.get(k, 0) for k in ("solved", "acceptable", "failed")})
        finally:
            backend.shutdown(executor)
        pending = lost
    bar.close()
    if errors:
        lines = "\n".join(f"  shard {i:05d}: {msg}" for i, msg in sorted(errors.items()))
        raise DispatchError(f"{len(errors)} of {len(jobs)} shards failed (the {len(reports)} others are recorded; "
                            f"re-run to retry only the missing ones):\n{lines}")
    return sorted(reports, key=lambda r: r["output"])
