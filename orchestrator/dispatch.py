"""Send shard jobs to an executor, record finished shards in the manifest as they land.

Each finished shard is recorded immediately, so a crash later loses nothing already computed. A
worker that dies (killed, out of memory) breaks a process pool: the shards it took down are resent
once on a fresh executor; shards that still fail are reported by name, after all others landed.
"""
from __future__ import annotations

from collections import Counter
from concurrent.futures import Executor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Callable

from tqdm import tqdm

from storage import RunDir
from workers.solve_shard import solve_shard


@dataclass(frozen=True)
class ShardJob:
    index: int
    task_shard: str
    output: str
    rows: int


class DispatchError(RuntimeError):
    """Some shards could not be solved; the others are recorded."""


def dispatch_shards(make_executor: Callable[[], Executor], jobs: list[ShardJob], problem_config: dict,
                    run_dir: RunDir, iteration: int, warm_from_targets: bool = True, retries: int = 1,
                    show_progress: bool = True, desc: str = "solve") -> list[dict]:
    counts: Counter = Counter()
    reports: list[dict] = []
    total = sum(j.rows for j in jobs)
    bar = tqdm(total=total, desc=desc, unit="task", disable=not show_progress, dynamic_ncols=True)
    pending = list(jobs)
    errors: dict[int, str] = {}
    for attempt in range(retries + 1):
        if not pending:
            break
        broken: list[ShardJob] = []
        executor = make_executor()
        try:
            futures = {executor.submit(solve_shard, j.task_shard, j.output, problem_config, warm_from_targets): j
                       for j in pending}
            for fut in as_completed(futures):
                job = futures[fut]
                try:
                    rep = fut.result().to_dict()
                except BrokenProcessPool as exc:
                    broken.append(job)
                    errors[job.index] = f"worker died: {exc}"
                    continue
                except Exception as exc:  # noqa: BLE001 - one bad shard must not lose the others
                    errors[job.index] = f"{type(exc).__name__}: {exc}"
                    continue
                errors.pop(job.index, None)
                run_dir.record_shard(iteration, "trajectories", rep["output"], rep["rows"],
                                     extra={"counts": rep["counts"], "cpu_s": rep["cpu_s"], "wall_s": rep["wall_s"]})
                mcap = rep["output"].rsplit(".", 1)[0] + ".mcap"
                run_dir.record_shard(iteration, "mcap", mcap, rep["rows"])
                reports.append(rep)
                counts.update(rep["counts"])
                bar.update(rep["rows"])
                bar.set_postfix({k: counts.get(k, 0) for k in ("solved", "acceptable", "failed")})
        finally:
            executor.shutdown(wait=True, cancel_futures=True)
        pending = broken
    bar.close()
    if errors:
        lines = "\n".join(f"  shard {i:05d}: {msg}" for i, msg in sorted(errors.items()))
        raise DispatchError(f"{len(errors)} of {len(jobs)} shards failed (the {len(reports)} others are recorded; "
                            f"re-run to retry only the missing ones):\n{lines}")
    return sorted(reports, key=lambda r: r["output"])
