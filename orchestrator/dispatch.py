"""Send shard jobs to an executor; hand each finished shard to the caller as it lands.

The caller (a stage) records each shard in the manifest from `on_done`, so a crash later loses
nothing already computed. A worker that dies (killed, out of memory, a lost node) is reported by the
backend as a worker loss: the shards it took down are resent (`retries` times each); where the loss
broke the executor (a process pool), it is replaced by a fresh one once the shards in flight have
landed. A shard that runs longer than `shard_timeout_s` is reported as timed out (its worker is
stopped when the executor is replaced), never waited for forever. Shards that still fail are
reported by name, after all others landed.

Progress: a tqdm bar on a terminal; otherwise (a cluster job's log) one plain line every
`progress_interval_s` seconds, e.g. `iter 0 solve: 350/1000 tasks (solved 340, acceptable 2, failed 8), 12.3 s`.
"""
from __future__ import annotations

import sys
import time
from collections import Counter, deque
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from orchestrator.executors import Backend
from workers.solve_shard import solve_shard

OUTCOMES = ("solved", "acceptable", "failed")  # always on the progress line; others ('infeasible') once seen
TICK_S = 0.5  # how often the dispatcher looks at timeouts and prints progress while waiting
PROGRESS_INTERVAL_S = 5.0


@dataclass(frozen=True)
class ShardJob:
    index: int
    task_shard: str
    output: str
    rows: int


class DispatchError(RuntimeError):
    """Some shards could not be solved; the others are recorded."""


class Progress:
    """tqdm on a terminal, plain periodic lines elsewhere (stderr, like tqdm), or nothing."""

    def __init__(self, total: int, desc: str, enabled: bool, interval_s: float = PROGRESS_INTERVAL_S,
                 stream=None):
        self.total, self.desc, self.interval_s = total, desc, interval_s
        self.stream = stream if stream is not None else sys.stderr
        self.done, self.counts = 0, Counter()
        self.first: list[float] = []  # first solve of each fresh worker, s
        self.later = [0.0, 0]  # the other solves: total s, count
        self.t0 = self.last = time.perf_counter()
        self.bar = None
        self.plain = False
        if enabled:
            if _isatty(self.stream):
                from tqdm import tqdm

                self.bar = tqdm(total=total, desc=desc, unit="task", dynamic_ncols=True, file=self.stream)
            else:
                self.plain = True

    def update(self, rows: int, counts: dict, report: dict | None = None) -> None:
        self.done += rows
        self.counts.update(counts)
        if report and report.get("first_solve_s"):  # timed apart: a fresh worker's first solve
            self.first.append(report["first_solve_s"])
        if report and report.get("later_solves"):
            self.later[0] += report["later_solve_s"]
            self.later[1] += report["later_solves"]
        if self.bar is not None:
            self.bar.update(rows)
            self.bar.set_postfix({k: self.counts.get(k, 0) for k in OUTCOMES})
        self.tick()

    def line(self) -> str:
        parts = ", ".join(f"{k} {self.counts.get(k, 0)}" for k in OUTCOMES)
        others = sorted(set(self.counts) - set(OUTCOMES))
        parts += "".join(f", {k} {self.counts[k]}" for k in others)
        line = f"{self.desc}: {self.done}/{self.total} tasks ({parts}), {time.perf_counter() - self.t0:.1f} s"
        if self.first:
            line += (f"; first solve on a fresh worker {sum(self.first) / len(self.first):.2f} s "
                     f"(mean of {len(self.first)})")
            if self.later[1]:
                line += f", the others {self.later[0] / self.later[1]:.3f} s"
        return line

    def tick(self, force: bool = False) -> None:
        now = time.perf_counter()
        if self.plain and (force or now - self.last >= self.interval_s):
            self.last = now
            print(self.line(), file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.tick(force=True)


def _isatty(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


MAX_LISTED = 3  # failed shards named in a DispatchError (the rest are counted)
MAX_REASON = 160  # characters of one shard's failure in it


def _stamp_path(output: str) -> Path:
    """Where a worker marks the moment it starts a shard (an atomic-write-style temporary name, so a
    stale one is removed by the next command that takes the run lock)."""
    out = Path(output)
    return out.parent / f".{out.name}.started.tmp"


def _stamped_call(stamp: str, fn: Callable, *args):
    """Run `fn(*args)` in the worker after marking its start: the shard timeout clock starts here, not
    when the executor queued the call (a spawned worker's start-up and imports are not the shard's)."""
    try:
        Path(stamp).touch()
    except OSError:
        pass
    return fn(*args)


def _short(text: str, limit: int = MAX_REASON) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


def dispatch_shards(backend: Backend, jobs: list[ShardJob], problem_config: dict,
                    on_done: Callable[[ShardJob, dict], None] | None, warm_from_targets: bool = True,
                    retries: int | None = None, show_progress: bool = True, desc: str = "solve",
                    shard_timeout_s: float | None = None, progress_interval_s: float = PROGRESS_INTERVAL_S,
                    worker_fn: Callable = solve_shard,
                    on_done_many: Callable[[list[tuple[ShardJob, dict]]], None] | None = None) -> list[dict]:
    """Solve `jobs` on `backend`; `on_done(job, report)` runs in this process for every finished shard.

    `on_done_many([(job, report), ...])` instead gets every shard that landed since the last call at
    once (one manifest update for all of them: its cost grows with the manifest, see RunDir.record_shards).

    `worker_fn(task_shard, output, problem_config, warm_from_targets) -> ShardReport` is what each
    worker runs (solve_shard; tests pass a stand-in, importable by the workers).

    `retries`: how often a shard that was running when its worker was lost is resent (default: the
    backend's `max_resends`, execution.max_resends); shards that had not started are not counted."""
    retries = backend.max_resends if retries is None else int(retries)
    progress = Progress(sum(j.rows for j in jobs), desc, show_progress and bool(jobs), progress_interval_s)
    timeout = float(shard_timeout_s) if shard_timeout_s else None
    reports: list[dict] = []
    errors: dict[int, str] = {}
    losses: Counter = Counter()
    alone: set[int] = set()  # shards lost beside another: resent one at a time to find which one kills
    queue = deque(jobs)
    if on_done_many is None:
        on_done_many = (lambda landed: [on_done(job, rep) for job, rep in landed]) if on_done else (lambda landed: None)
    try:
        while queue:
            _run_executor(backend, queue, (problem_config, warm_from_targets), worker_fn, on_done_many, retries,
                          timeout, progress, reports, errors, losses, alone)
    finally:
        progress.close()
    if errors:
        items = sorted(errors.items())
        lines = "\n".join(f"  shard {i:05d}: {_short(msg)}" for i, msg in items[:MAX_LISTED])
        more = f"\n  and {len(items) - MAX_LISTED} more" if len(items) > MAX_LISTED else ""
        hint = ("re-run to retry only the missing ones" if not any("timed out" in m for m in errors.values()) else
                "re-run to retry only the missing ones; a limit too small for them: --shard-timeout SECONDS, "
                "or execution.shard_timeout_s in the config given with --config")
        raise DispatchError(f"{len(errors)} of {len(jobs)} shards failed (the {len(reports)} others are recorded; "
                            f"{hint}):\n{lines}{more}")
    return sorted(reports, key=lambda r: r["output"])


def _run_executor(backend, queue, common, worker_fn, on_done_many, retries, timeout, progress, reports, errors,
                  losses, alone) -> None:
    """One executor's life: submit from `queue` until it is empty or the executor must be replaced.

    A broken pool fails every shard in flight, and nothing says which one killed it: when several
    are lost at once (and resends are allowed) none is charged, and each is resent alone (`alone`),
    so the one that kills its worker is charged and the ones that ran beside it land."""
    executor = backend.create()
    cap = backend.max_in_flight(timeout=bool(timeout))
    submit_many = getattr(executor, "submit_many", None) if cap is None else None
    in_flight: dict[Future, list] = {}  # future -> [job, time it was first seen running]
    replace = abandon = False
    fatal = None  # an error after which nothing in flight can land (BackendSpec: an exception's stops_dispatch)
    try:
        while in_flight or (queue and not replace):
            if submit_many is not None and queue and not replace:  # e.g. one Slurm job array
                batch = list(queue)
                queue.clear()
                if timeout:
                    futs = submit_many(_stamped_call, [((str(_stamp_path(j.output)), worker_fn, j.task_shard,
                                                         j.output, *common), {}) for j in batch])
                else:
                    futs = submit_many(worker_fn, [((j.task_shard, j.output, *common), {}) for j in batch])
                in_flight.update({f: [j, None] for f, j in zip(futs, batch)})
            while queue and not replace and (cap is None or len(in_flight) < cap):
                if in_flight and (queue[0].index in alone or any(e[0].index in alone for e in in_flight.values())):
                    break  # a shard under suspicion runs with nothing beside it
                job = queue.popleft()
                try:
                    if timeout:
                        stamp = _stamp_path(job.output)
                        stamp.unlink(missing_ok=True)
                        fut = executor.submit(_stamped_call, str(stamp), worker_fn, job.task_shard, job.output,
                                              *common)
                    else:
                        fut = executor.submit(worker_fn, job.task_shard, job.output, *common)
                except Exception as exc:  # noqa: BLE001 - a pool broken by a loss refuses new work
                    if not backend.is_worker_loss(exc):
                        raise
                    queue.appendleft(job)
                    replace = True
                    break
                in_flight[fut] = [job, None]
            if not in_flight:
                break
            done, _ = wait(list(in_flight), timeout=TICK_S, return_when=FIRST_COMPLETED)
            landed, lost_now = [], []
            for fut in done:
                job, _started = in_flight.pop(fut)
                if timeout:
                    _stamp_path(job.output).unlink(missing_ok=True)
                try:
                    rep = fut.result().to_dict()
                except Exception as exc:  # noqa: BLE001 - one bad shard must not lose the others
                    if getattr(exc, "stops_dispatch", False):  # the backend lost its cluster (a Dask scheduler)
                        fatal = fatal or exc
                    elif backend.is_worker_loss(exc):
                        # Only shards in flight get here, and the dispatcher keeps no more in flight than
                        # the backend runs at once (BackendSpec.in_flight): a shard still queued is never
                        # counted as lost when a worker dies.
                        lost_now.append((job, type(exc).__name__))
                        replace = replace or backend.spec.recreate_on_loss
                    else:
                        errors[job.index] = f"{type(exc).__name__}: {exc}"
                    continue
                landed.append((job, rep))
            shared = len(lost_now) > 1 and retries > 0 and submit_many is None
            for job, why in lost_now:
                if shared and job.index not in alone:  # lost beside another: not charged, resent alone
                    alone.add(job.index)
                    errors[job.index] = f"worker lost beside another shard ({why}); resent alone"
                    queue.append(job)
                    continue
                losses[job.index] += 1
                errors[job.index] = (f"worker lost {losses[job.index]} times (resent up to "
                                     f"{retries}, execution.max_resends): {why}")
                if losses[job.index] <= retries:
                    queue.append(job)
            if landed:
                on_done_many(landed)  # recorded before anything else can fail
                for job, rep in landed:
                    errors.pop(job.index, None)
                    reports.append(rep)
                    progress.update(rep["rows"], rep["counts"], rep)
            if fatal is not None:
                raise DispatchError(f"{fatal} ({len(reports)} shards recorded by this command)")
            if timeout:
                now = time.time()  # the stamps' clock
                for fut, entry in list(in_flight.items()):
                    if entry[1] is None and fut.running():
                        try:  # when the worker started the shard (not when it was sent it)
                            entry[1] = _stamp_path(entry[0].output).stat().st_mtime
                        except OSError:
                            pass
                    if entry[1] is not None and now - entry[1] > timeout:
                        del in_flight[fut]
                        fut.cancel()
                        _stamp_path(entry[0].output).unlink(missing_ok=True)
                        errors[entry[0].index] = (f"timed out: still running after {timeout:g} s "
                                                  f"(execution.shard_timeout_s); its worker was stopped")
                        replace = abandon = True  # the stuck worker holds a slot: start afresh when the rest landed
            progress.tick()
    except BaseException:
        abandon = True  # interrupted: do not wait for shards nobody will record
        raise
    finally:
        backend.shutdown(executor, abandon=abandon or bool(in_flight))
