"""'slurm': every shard a Slurm job, submitted with submitit as one job array (one shard per element).

`execution.options` (all optional): `partition`, `time` (minutes per shard job, default 60), `mem`
(e.g. '4G'), `cpus_per_task` (default 1: one solver per job), `account`, `qos`,
`array_parallelism` (elements running at once, default 256), `setup` (shell lines run before the
worker, e.g. `source /path/venv/bin/activate`), `additional` (any other sbatch flag: {name: value}),
`max_requeue` (times a job is requeued after a timeout or preemption, default 3), `folder` (submitit's
pickles and the job logs; default `<run_dir>/slurm_logs`), `poll_s` (how often job states are read,
default 2), `cluster` ('slurm', or 'local': the same jobs as local processes, for tests and laptops).

A shard job that is preempted or reaches its time limit is requeued by submitit (the call is
`Checkpointable`: it is resubmitted with the same arguments; solve_shard reuses a finished output).
A job that ends without a result (node failure, killed, out of requeues) is this backend's worker
loss, which the dispatcher resends once more. The run directory and the Python environment must be
on a filesystem the compute nodes share, at the same path: jobs write their shards there.
"""
from __future__ import annotations

import os
import shutil
import sys
import threading
import time
from concurrent.futures import Executor, Future
from pathlib import Path

from gtl_pipeline.checks import ConfigError, check, check_choice, check_float, check_int, check_mapping, short_repr

from .base import WORKER_ENV, BackendSpec, settle
from .slurm_state import accounting_off, queue_watcher

OPTIONS = {
    "cluster": "'slurm' (default) or 'local' (the same jobs as local processes: tests, laptops)",
    "partition": "Slurm partition (--partition)",
    "time": "time limit of one shard job in minutes (--time; default 60)",
    "mem": "memory of one shard job, e.g. '4G' (--mem)",
    "cpus_per_task": "CPUs of one shard job (--cpus-per-task; default 1: one solver per job)",
    "account": "Slurm account (--account)",
    "qos": "quality of service (--qos)",
    "array_parallelism": "array elements running at once (the %N of --array; default 256)",
    "setup": "shell lines run before the worker (e.g. 'module load python', 'source venv/bin/activate')",
    "additional": "other sbatch flags, {name: value} (e.g. {constraint: cpu})",
    "max_requeue": "how often a job is requeued after a timeout or preemption (default 3)",
    "folder": "submitit's folder: pickled calls and job logs (default: <run_dir>/slurm_logs)",
    "poll_s": "seconds between reads of the job states (default 2)",
    "job_name": "Slurm job name (default 'gtl')",
}
DEFAULT_TIME_MIN = 60


class SlurmJobLost(RuntimeError):
    """A shard job ended without a result (node failure, cancelled, killed, out of requeues)."""


class ShardJobFailed(RuntimeError):
    """The shard's function raised inside its job (the job's own traceback is in the message)."""


def _loss_types() -> tuple[type[BaseException], ...]:
    return (SlurmJobLost,)


def _one_line(text: str) -> bool:
    return not any(ord(c) < 32 or ord(c) == 127 for c in text)


def check_options(options: dict) -> None:
    import importlib.util

    if importlib.util.find_spec("submitit") is None:
        raise ConfigError("execution.executor: 'slurm' needs the Python package 'submitit' (pip install submitit)")
    cluster = check_choice("execution.options.cluster", options.get("cluster", "slurm"), ("slurm", "local"))
    if cluster == "slurm" and shutil.which("sbatch") is None:
        raise ConfigError("execution.options.cluster: no Slurm on this machine (sbatch not found); submit from a "
                          "login node, or use cluster: local to run the jobs as local processes")
    time_min = options.get("time", DEFAULT_TIME_MIN)
    check_int("execution.options.time", time_min, 1, 10_000_000)
    for key in ("partition", "mem", "account", "qos", "folder", "job_name"):
        if options.get(key) is not None:
            check(isinstance(options[key], str) and bool(options[key].strip()), f"execution.options.{key}",
                  f"must be a non-empty string, got {short_repr(options[key])}")
            check(_one_line(options[key]), f"execution.options.{key}",
                  "must be one line without control characters (it becomes an #SBATCH line)")
    for key, low in (("cpus_per_task", 1), ("array_parallelism", 1), ("max_requeue", 0)):
        if options.get(key) is not None:
            check_int(f"execution.options.{key}", options[key], low, 1_000_000)
    if options.get("poll_s") is not None:
        check_float("execution.options.poll_s", options["poll_s"], 0.0, 3600.0, low_open=True)
    setup = options.get("setup")
    if setup is not None:
        check(isinstance(setup, list) and all(isinstance(s, str) for s in setup), "execution.options.setup",
              f"must be a list of shell lines, got {short_repr(setup)}")
    if options.get("additional") is not None:
        extra = check_mapping("execution.options.additional", options["additional"])
        for k, v in extra.items():
            check(isinstance(v, (str, int, float, bool)), f"execution.options.additional.{k}",
                  f"must be a string or a number, got {short_repr(v)}")
            check(_one_line(str(k)) and _one_line(str(v)), f"execution.options.additional.{k}",
                  "must be one line without control characters (it becomes an #SBATCH line)")


def signal_delay_s(time_min: int) -> int:
    """Seconds before the time limit at which Slurm sends the USR2 warning that makes submitit requeue.

    submitit's default is 90 s. slurmctld sends the warning at its first periodic check (every ~30 s)
    within warning + 30 s of the end, so with `--time` of 1 minute a 90 s warning arrives at once,
    possibly before the job's Python has installed submitit's handler: USR2's default action kills
    the job (FAILED, never requeued). Keep the warning due no sooner than ~10 s after the start."""
    return int(min(90, max(5, 60 * time_min - 40)))


def sbatch_parameters(options: dict) -> dict:
    """submitit SlurmExecutor parameters of the options (what ends up as #SBATCH lines)."""
    time_min = int(options.get("time", DEFAULT_TIME_MIN))
    params = {"job_name": options.get("job_name", "gtl"), "time": time_min,
              "signal_delay_s": signal_delay_s(time_min),
              "cpus_per_task": int(options.get("cpus_per_task", 1)), "nodes": 1, "ntasks_per_node": 1,
              "setup": [*(f"export {k}={v}" for k, v in WORKER_ENV.items()), *(options.get("setup") or [])]}
    for key in ("partition", "mem", "account", "qos"):
        if options.get(key) is not None:
            params[key] = options[key]
    if options.get("array_parallelism") is not None:
        params["array_parallelism"] = int(options["array_parallelism"])
    if options.get("additional"):
        params["additional_parameters"] = {k.replace("_", "-"): v for k, v in options["additional"].items()}
    return params


def folder_of(options: dict) -> Path:
    if options.get("folder"):
        return Path(options["folder"]).absolute()
    if options.get("run_dir"):
        from storage import RunDir  # the run directory's layout is storage's

        return RunDir(options["run_dir"]).job_log_dir()
    return Path("slurm_logs").absolute()


def sbatch_script(options: dict, n_shards: int, python: str | None = None) -> str:
    """The sbatch script submitit submits for an array of `n_shards` shard jobs (no Slurm needed)."""
    import shlex

    from submitit.slurm.slurm import _make_sbatch_string

    folder = folder_of(options)
    command = " ".join([python or shlex.quote(sys.executable), "-u -m submitit.core._submit",
                        shlex.quote(str(folder))])
    return _make_sbatch_string(command=command, folder=folder, map_count=n_shards, **sbatch_parameters(options))


class ShardCall:
    """The callable a shard job runs. Checkpointable (submitit looks for `checkpoint`): a preempted or
    timed-out job is requeued with the same arguments (solve_shard reuses a finished output and redoes
    an unfinished one)."""

    def __init__(self, fn):
        self.fn = fn

    def __call__(self, *args, **kwargs):
        os.environ.update(WORKER_ENV)
        return self.fn(*args, **kwargs)

    def checkpoint(self, *args, **kwargs):
        from submitit.helpers import DelayedSubmission

        return DelayedSubmission(self, *args, **kwargs)


class SubmititExecutor(Executor):
    """A `concurrent.futures.Executor` over a submitit executor: each submission a job, `submit_many`
    one job array; a thread polls the jobs and settles the futures (running once the job runs)."""

    def __init__(self, executor, poll_s: float = 2.0, watcher=None, ledger: Path | None = None):
        self.executor, self.poll_s = executor, poll_s
        self.ledger = ledger  # the ids of the jobs in flight, for the next orchestrator if this one dies
        self.watcher = watcher  # job states from squeue where sacct cannot answer (slurm_state.py)
        self._jobs: list[tuple[object, Future]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False

    def submit(self, fn, /, *args, **kwargs) -> Future:
        return self.submit_many(fn, [(args, kwargs)])[0]

    def submit_many(self, fn, calls: list[tuple[tuple, dict]]) -> list[Future]:
        """Submit fn(*args, **kwargs) for each call, as one job array where the cluster has arrays."""
        if self._closed:
            raise RuntimeError("cannot schedule new futures after shutdown")
        call = ShardCall(fn)
        if len(calls) == 1:
            jobs = [self.executor.submit(call, *calls[0][0], **calls[0][1])]
        else:
            with self.executor.batch():
                delayed = [self.executor.submit(call, *a, **kw) for a, kw in calls]
            jobs = [d.job if hasattr(d, "job") else d for d in delayed]
        if self.watcher is not None:
            for job in jobs:
                job.watcher = self.watcher
                self.watcher.register_job(job.job_id)
        futures = [Future() for _ in jobs]
        if self.ledger is not None:
            with open(self.ledger, "a") as fh:
                fh.write("".join(f"{job.job_id}\n" for job in jobs))
        with self._lock:
            self._jobs.extend(zip(jobs, futures))
        if self._thread is None:
            self._thread = threading.Thread(target=self._poll, name="gtl-submitit-poll", daemon=True)
            self._thread.start()
        return futures

    def _poll(self) -> None:
        while True:
            with self._lock:
                jobs = list(self._jobs)
            for job, fut in jobs:
                self._update(job, fut)
            with self._lock:
                self._jobs = [(j, f) for j, f in self._jobs if not f.done()]
                idle = not self._jobs
            if self._stop.is_set() and idle:
                return
            self._stop.wait(self.poll_s) if not self._stop.is_set() else time.sleep(self.poll_s)

    @staticmethod
    def _update(job, fut: Future) -> None:
        if fut.done():
            return
        try:
            done = job.done()
            if not done:
                if not fut.running() and job.state in ("RUNNING", "COMPLETING"):
                    settle(fut.set_running_or_notify_cancel)
                return
            result = job.result()
        except Exception as exc:  # noqa: BLE001 - delivered through the future
            from submitit.core.utils import FailedJobError, UncompletedJobError

            if isinstance(exc, FailedJobError) and "Job not requeued because" not in str(exc):
                settle(fut.set_exception, ShardJobFailed(_last_error(str(exc), job)))
            elif isinstance(exc, (UncompletedJobError, FailedJobError)):  # no result, or out of requeues
                lost = SlurmJobLost(f"job {job.job_id} ended without a result (state {job.state}); "
                                    f"logs: {job.paths.stdout}, {job.paths.stderr}")
                print(f"slurm: {lost}: a worker loss, resent up to execution.max_resends times", file=sys.stderr, flush=True)
                settle(fut.set_exception, lost)
            else:
                settle(fut.set_exception, exc)
            return
        settle(fut.set_result, result)

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        if self._closed:
            return
        self._closed = True
        if cancel_futures or not wait:
            with self._lock:
                left = [(j, f) for j, f in self._jobs if not f.done()]
            for job, fut in left:
                try:
                    job.cancel(check=False)
                except Exception:  # noqa: BLE001 - best effort (scancel unavailable, job gone)
                    pass
                if not fut.cancel():
                    settle(fut.set_exception, SlurmJobLost(f"job {job.job_id} was cancelled"))
                else:
                    settle(fut.set_running_or_notify_cancel)
        self._stop.set()
        if wait and self._thread is not None:
            self._thread.join()
        if self.ledger is not None:
            self.ledger.unlink(missing_ok=True)


def _last_error(message: str, job) -> str:
    """The exception line of a job's traceback (the full one is in the job's log)."""
    lines = [ln for ln in message.splitlines() if ln.strip() and not ln.startswith("-")]
    exc_lines = [ln for ln in lines if not ln.startswith((" ", "Traceback", "Job (task", "You can check", "or at"))]
    return f"{exc_lines[-1] if exc_lines else lines[-1]} (job {job.job_id}; log {job.paths.stderr})"


LEDGER = "jobs_in_flight.txt"


def cancel_leftovers(folder: Path, timeout_s: float = 120.0) -> list[str]:
    """Cancel the jobs an earlier orchestrator of this folder submitted and never saw end (it was killed).

    Their outputs would land unrecorded while this orchestrator solves the same shards again: cancel
    them and wait until they have left the queue (an output one finished meanwhile is reused by
    solve_shard, an unrecorded one is moved aside by the stage). Returns the ids still queued."""
    ledger = folder / LEDGER
    try:
        ids = sorted({ln.strip() for ln in ledger.read_text().splitlines() if ln.strip()})
    except OSError:
        return []
    from .slurm_state import queued

    live = sorted(set(ids) & queued(active_only=True))  # still pending or running
    if live:
        import subprocess

        subprocess.run(["scancel", *live], capture_output=True, timeout=60)
        deadline = time.time() + timeout_s
        while time.time() < deadline and set(live) & set(queued(active_only=True)):
            time.sleep(0.5)
        print(f"slurm: cancelled {len(live)} job(s) left running by an earlier orchestrator of this run "
              f"({', '.join(live[:5])}{' ...' if len(live) > 5 else ''}); their shards are solved again",
              file=sys.stderr, flush=True)
    ledger.unlink(missing_ok=True)
    return live


def create(workers: int, options: dict) -> Executor:
    import submitit

    folder = folder_of(options)
    requeue = int(options.get("max_requeue", 3))
    if options.get("cluster", "slurm") == "local":
        ex = submitit.LocalExecutor(folder, max_num_timeout=requeue)
        ex.update_parameters(timeout_min=int(options.get("time", DEFAULT_TIME_MIN)),
                             setup=list(options.get("setup") or []))
    else:
        try:
            ex = submitit.SlurmExecutor(folder, max_num_timeout=requeue)
        except RuntimeError as exc:
            raise ConfigError(f"execution.options.cluster: {exc}") from None
        ex.update_parameters(**sbatch_parameters(options))
        folder.mkdir(parents=True, exist_ok=True)
        cancel_leftovers(folder)
        watcher = queue_watcher() if accounting_off() else None  # sacct fails on every poll there: squeue
        return SubmititExecutor(ex, poll_s=float(options.get("poll_s", 2.0)), watcher=watcher,
                                ledger=folder / LEDGER)
    return SubmititExecutor(ex, poll_s=float(options.get("poll_s", 2.0)))


def in_flight(workers: int, options: dict) -> int | None:
    """Local jobs are processes of this machine: at most `workers` at once. Slurm queues the array itself."""
    return workers if options.get("cluster", "slurm") == "local" else None


BACKEND_SPEC = BackendSpec(name="slurm", factory=create, loss_types=_loss_types(), options=OPTIONS,
                           check_options=check_options, recreate_on_loss=False, in_flight=in_flight,
                           trusted_only=("setup", "additional"))
