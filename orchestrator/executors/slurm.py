"""'slurm': every shard a Slurm job, submitted with submitit as one job array (one shard per element).

`execution.options` (all optional): `partition`, `time` (minutes per shard job, default 60), `mem`
(e.g. '4G'), `cpus_per_task` (default 1: one solver per job), `account`, `qos`,
`array_parallelism` (elements running at once, default 256), `setup` (shell lines run before the
worker, e.g. `source /path/venv/bin/activate`), `additional` (any other sbatch flag: {name: value}),
`max_requeue` (times a job is requeued after a timeout or preemption, default 3), `folder` (submitit's
pickles and the job logs; default `<run_dir>/slurm_logs`), `poll_s` (how often job states are read,
default 2), `cluster` ('slurm', or 'local': the same jobs as local processes, for tests and laptops),
`pull` (default false: one shard per array element; true: the pull mode below).

A shard job that is preempted or reaches its time limit is requeued by submitit (the call is
`Checkpointable`: it is resubmitted with the same arguments; solve_shard reuses a finished output).
A job that ends without a result (node failure, killed, out of requeues) is this backend's worker
loss, which the dispatcher resends once more. The run directory and the Python environment must be
on a filesystem the compute nodes share, at the same path: jobs write their shards there.

Pull mode (`pull: true`): a submission of n shards is one array of min(execution.workers,
array_parallelism, n) elements, each a worker that walks the shard list in order and solves what is
left: it skips a shard finished by another element, claims the next one atomically (a claim file
created with O_CREAT|O_EXCL in the submission's folder `<folder>/pull/<tag>/`, holding the element's
id `ARRAYID_TASKID`), solves it with the shard function (one process: the NLP is built once per
element, solve_shard's per-process cache), records it in the run's manifest itself (as `worker
solve-shard --record` does; a flock'd update), writes the shard's report beside the claim and goes
on. This orchestrator reads those reports as they appear (progress, per-shard records). A requeued
element (time limit, preemption) retakes the claims holding its own id; a cancelled or killed one
leaves its claim: once every element of the array has ended, each shard without a report counts as a
worker loss (the claims of that submission are removed) and the dispatcher resends it, as a new pull
array. Elements still pending when every shard has landed are cancelled (they would find nothing to do).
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
    "pull": "true: an array of min(execution.workers, array_parallelism, shards) elements, each solving shards "
            "until none is left (one job start and one NLP build per element; default false: one job per shard)",
}
PULL_DIR = "pull"  # under the submitit folder: one folder of claims and reports per pull submission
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
    if options.get("pull") is not None:
        check(isinstance(options["pull"], bool), "execution.options.pull",
              f"must be true or false, got {short_repr(options['pull'])}")
        check(not (options["pull"] and cluster == "local"), "execution.options.pull",
              "needs cluster: slurm (with cluster: local the jobs are already this machine's worker processes)")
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


def element_id() -> str:
    """This array element's id (ARRAYID_TASKID; a lone job's id), the same after a requeue."""
    array, task = os.environ.get("SLURM_ARRAY_JOB_ID"), os.environ.get("SLURM_ARRAY_TASK_ID")
    if array and task:
        return f"{array}_{task}"
    return os.environ.get("SLURM_JOB_ID") or f"pid{os.getpid()}"


def claim(path: Path, me: str) -> bool:
    """Take the claim file atomically (O_CREAT|O_EXCL); True also when it holds `me` already (this
    element was requeued while it solved that shard)."""
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        try:
            return path.read_text().strip() == me
        except OSError:
            return False
    with os.fdopen(fd, "w") as fh:
        fh.write(f"{me}\n")
    return True


def _write_json(path: Path, payload: dict) -> None:
    import json

    tmp = path.with_name(f"{path.name}.{os.getpid()}.part")
    tmp.write_text(json.dumps(payload, default=str))
    os.replace(tmp, path)  # a report is there whole or not at all


def _record_in_run(report: dict) -> None:
    """Record the output in the manifest of the run it lies in (what `solve-shard --record` does), so
    that it survives this orchestrator; outside a run, or for an output the run does not take that
    way, the orchestrator records it from the report."""
    from storage.run_dir import find_run

    if find_run(Path(report["output"]).absolute()) is None:
        return
    from orchestrator.submit import record_worker_output

    try:
        record_worker_output(report)
    except Exception as exc:  # noqa: BLE001 - the orchestrator records (or refuses) it from the report
        print(f"gtl pull: {report['output']} not recorded here ({type(exc).__name__}: {exc}); the orchestrator "
              "records it", file=sys.stderr, flush=True)


class PullCall:
    """What one element of a pull array runs: the shards of `calls`, in order, until none is left.

    For shard i: skip it when its report `i.done` exists (finished by another element), else claim it
    (`i.claim`, O_EXCL; an element of this array that holds it is solving it), run `fn(*args)` (the
    same shard function as a one-shard job: solve_shard reuses a finished output, and its per-process
    cache builds the NLP once per element), record the output in the run, write `i.done` (the report,
    or the shard's error: one bad shard does not stop the element). Checkpointable like ShardCall: a
    requeued element walks the list again and retakes its own claims. Returns the reports it wrote."""

    def __init__(self, fn, calls: list[tuple[tuple, dict]], folder: str):
        self.fn, self.calls, self.folder = fn, calls, folder

    def __call__(self) -> list[dict]:
        import traceback

        os.environ.update(WORKER_ENV)
        me, folder, written = element_id(), Path(self.folder), []
        for i, (args, kwargs) in enumerate(self.calls):
            done = folder / f"{i}.done"
            if done.exists() or not claim(folder / f"{i}.claim", me):
                continue
            try:
                rep = self.fn(*args, **kwargs)
                rep = rep.to_dict() if hasattr(rep, "to_dict") else dict(rep)
                _record_in_run(rep)
                payload = {"report": rep, "element": me}
            except Exception as exc:  # noqa: BLE001 - reported for this shard; the element goes on
                payload = {"error": f"{type(exc).__name__}: {exc}", "element": me,
                           "traceback": traceback.format_exc()[-4000:]}
                print(payload["traceback"], file=sys.stderr, flush=True)
            _write_json(done, payload)
            written.append({"index": i, **payload})
        return written

    def checkpoint(self, *args, **kwargs):
        from submitit.helpers import DelayedSubmission

        return DelayedSubmission(self, *args, **kwargs)


class _PullFuture(Future):
    """A pull shard's future: cancelling it while it runs (the dispatcher's shard timeout) cancels the
    element that holds its claim (the other elements and the resend take the rest)."""

    def __init__(self, stop_holder):
        super().__init__()
        self._stop_holder = stop_holder

    def cancel(self) -> bool:
        if super().cancel():
            return True
        if self.running():
            self._stop_holder(self)
        return False


class _PullArray:
    """One pull submission: its element jobs, one future per shard, its folder of claims and reports."""

    def __init__(self, jobs: list, futures: list[Future], folder: Path):
        self.jobs, self.futures, self.folder = jobs, futures, folder
        self.ended: set[str] = set()  # element jobs seen to end
        self.trimmed = False  # pending elements cancelled once every shard had landed

    def settled(self) -> bool:
        return all(f.done() for f in self.futures)


class SubmititExecutor(Executor):
    """A `concurrent.futures.Executor` over a submitit executor: each submission a job, `submit_many`
    one job array; a thread polls the jobs and settles the futures (running once the job runs)."""

    def __init__(self, executor, poll_s: float = 2.0, watcher=None, ledger: Path | None = None,
                 pull: int = 0, pull_root: Path | None = None):
        self.executor, self.poll_s = executor, poll_s
        self.ledger = ledger  # the ids of the jobs in flight, for the next orchestrator if this one dies
        self.watcher = watcher  # job states from squeue where sacct cannot answer (slurm_state.py)
        self.pull, self.pull_root = int(pull), pull_root  # pull mode: at most this many elements per array
        self._jobs: list[tuple[object, Future]] = []
        self._pulls: list[_PullArray] = []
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
        if self.pull:
            return self._submit_pull(fn, calls)
        call = ShardCall(fn)
        jobs = self._submit_jobs(lambda: self.executor.submit(call, *calls[0][0], **calls[0][1]),
                                 [lambda a=a, kw=kw: self.executor.submit(call, *a, **kw) for a, kw in calls])
        futures = [Future() for _ in jobs]
        with self._lock:
            self._jobs.extend(zip(jobs, futures))
        self._start_polling()
        return futures

    def _submit_jobs(self, one, many: list) -> list:
        """Submit one job (`one()`) or an array (each of `many` inside one batch); register and ledger them."""
        if len(many) == 1:
            jobs = [one()]
        else:
            with self.executor.batch():
                delayed = [submit() for submit in many]
            jobs = [d.job if hasattr(d, "job") else d for d in delayed]
        if self.watcher is not None:
            for job in jobs:
                job.watcher = self.watcher
                self.watcher.register_job(job.job_id)
        if self.ledger is not None:
            with open(self.ledger, "a") as fh:
                fh.write("".join(f"{job.job_id}\n" for job in jobs))
        return jobs

    def _submit_pull(self, fn, calls: list[tuple[tuple, dict]]) -> list[Future]:
        """One array of min(self.pull, len(calls)) PullCall elements; one future per call."""
        import uuid

        folder = (self.pull_root or Path(".")) / f"{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:8]}"
        folder.mkdir(parents=True, exist_ok=False)
        call = PullCall(fn, list(calls), str(folder))
        n = max(1, min(self.pull, len(calls)))
        jobs = self._submit_jobs(lambda: self.executor.submit(call), [lambda: self.executor.submit(call)] * n)
        futures = [_PullFuture(self._stop_holder) for _ in calls]
        with self._lock:
            self._pulls.append(_PullArray(jobs, futures, folder))
        self._start_polling()
        return futures

    def _start_polling(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._poll, name="gtl-submitit-poll", daemon=True)
            self._thread.start()

    def _poll(self) -> None:
        while True:
            with self._lock:
                jobs, pulls = list(self._jobs), list(self._pulls)
            for job, fut in jobs:
                self._update(job, fut)
            finished = [arr for arr in pulls if self._update_pull(arr)]
            with self._lock:
                self._jobs = [(j, f) for j, f in self._jobs if not f.done()]
                self._pulls = [a for a in self._pulls if a not in finished]
                idle = not self._jobs and not self._pulls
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

    def _stop_holder(self, fut: Future) -> None:
        """Cancel the element solving this (timed-out) shard."""
        with self._lock:
            found = [(arr, arr.futures.index(fut)) for arr in self._pulls if fut in arr.futures]
        for arr, i in found:
            holder = _read(arr.folder / f"{i}.claim")
            for job in arr.jobs:
                if job.job_id == holder and job.job_id not in arr.ended:
                    _cancel(job)

    @staticmethod
    def _read_report(arr: _PullArray, i: int, fut: Future) -> bool:
        """Settle shard i's future from its report file, if the file is there."""
        import json

        path = arr.folder / f"{i}.done"
        try:
            payload = json.loads(path.read_text())
        except FileNotFoundError:
            return False
        except (OSError, ValueError):  # only whole files are renamed into place: unreadable is not ours
            return False
        if "report" in payload:
            from workers.solve_shard import ShardReport

            rep = payload["report"]
            known = {k: v for k, v in rep.items() if k in ShardReport.__dataclass_fields__}
            settle(fut.set_result, ShardReport(**known))
        else:
            settle(fut.set_exception, ShardJobFailed(f"{payload.get('error')} (pull element {payload.get('element')}; "
                                                     f"log {_log_of(arr, payload.get('element'))})"))
        return True

    def _update_pull(self, arr: _PullArray) -> bool:
        """Settle the shards of a pull array whose reports appeared; once every element has ended, the
        shards without a report are worker losses (resent by the dispatcher). True when it is over."""
        for i, fut in enumerate(arr.futures):
            if not fut.done() and not self._read_report(arr, i, fut) and not fut.running() \
                    and (arr.folder / f"{i}.claim").exists():
                settle(fut.set_running_or_notify_cancel)  # an element started it (the shard timeout's clock)
        for job in arr.jobs:
            if job.job_id in arr.ended:
                continue
            try:
                if not job.done():
                    continue
            except Exception:  # noqa: BLE001 - a state read that failed: try again at the next poll
                continue
            arr.ended.add(job.job_id)
            try:
                job.result()
            except Exception as exc:  # noqa: BLE001 - reported; its unfinished shards are resent below
                if not arr.settled():
                    print(f"slurm: pull element {job.job_id} ended without a result (state {job.state}; "
                          f"{_short_exc(exc)}); logs: {job.paths.stdout}, {job.paths.stderr}: the shards it "
                          "left unfinished are resent once the array has ended", file=sys.stderr, flush=True)
        if arr.settled() and not arr.trimmed and len(arr.ended) < len(arr.jobs):
            arr.trimmed = True  # elements that have not started would find nothing left to do
            for job in arr.jobs:
                if job.job_id not in arr.ended and job.state in ("PENDING", "REQUEUED"):
                    _cancel(job)
        if len(arr.ended) < len(arr.jobs):
            return False
        for i, fut in enumerate(arr.futures):
            if not fut.done() and not self._read_report(arr, i, fut):
                holder = _read(arr.folder / f"{i}.claim")
                lost = SlurmJobLost(f"shard {i} of pull array {arr.folder.name} was left unfinished "
                                    f"({'claimed by element ' + holder if holder else 'never claimed'}) and every "
                                    f"element has ended; logs: {_log_of(arr, holder)}")
                print(f"slurm: {lost}: a worker loss, resent up to execution.max_resends times", file=sys.stderr,
                      flush=True)
                settle(fut.set_exception, lost)
        shutil.rmtree(arr.folder, ignore_errors=True)  # its claims are stale now: the resend starts afresh
        return True

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        if self._closed:
            return
        self._closed = True
        if cancel_futures or not wait:
            with self._lock:
                pulls = list(self._pulls)
            for arr in pulls:  # every element still queued or running: nothing will wait for them
                if not wait or not arr.settled():
                    for job in arr.jobs:
                        if job.job_id not in arr.ended:
                            _cancel(job)
                    for fut in arr.futures:
                        if fut.done():
                            continue
                        if not fut.cancel():
                            settle(fut.set_exception, SlurmJobLost(f"pull array {arr.folder.name} was cancelled"))
                        else:
                            settle(fut.set_running_or_notify_cancel)
                    arr.ended |= {job.job_id for job in arr.jobs}
                else:  # every shard landed: elements still pending have nothing left to do
                    for job in arr.jobs:
                        if job.job_id not in arr.ended and job.state in ("PENDING", "REQUEUED"):
                            _cancel(job)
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
        for arr in self._pulls:
            shutil.rmtree(arr.folder, ignore_errors=True)
        if self.ledger is not None:
            self.ledger.unlink(missing_ok=True)


def _cancel(job) -> None:
    try:
        job.cancel(check=False)
    except Exception:  # noqa: BLE001 - best effort (scancel unavailable, job gone)
        pass


def _read(path: Path) -> str:
    try:
        return path.read_text().strip()
    except OSError:
        return ""


def _short_exc(exc: BaseException) -> str:
    lines = [ln for ln in str(exc).splitlines() if ln.strip()]
    return f"{type(exc).__name__}: {lines[0][:160] if lines else ''}"


def _log_of(arr: _PullArray, element: str | None) -> str:
    """The stderr log of the element with that id (or of the array's first element)."""
    for job in arr.jobs:
        if element and job.job_id == element:
            return str(job.paths.stderr)
    return str(arr.jobs[0].paths.stderr) if arr.jobs else "?"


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
    shutil.rmtree(folder / PULL_DIR, ignore_errors=True)  # its pull arrays' claims: stale, their jobs are gone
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
        pull = min(int(workers), int(options.get("array_parallelism", 256))) if options.get("pull") else 0
        return SubmititExecutor(ex, poll_s=float(options.get("poll_s", 2.0)), watcher=watcher,
                                ledger=folder / LEDGER, pull=pull, pull_root=folder / PULL_DIR)
    return SubmititExecutor(ex, poll_s=float(options.get("poll_s", 2.0)))


def in_flight(workers: int, options: dict) -> int | None:
    """Local jobs are processes of this machine: at most `workers` at once. Slurm queues the array itself."""
    return workers if options.get("cluster", "slurm") == "local" else None


BACKEND_SPEC = BackendSpec(name="slurm", factory=create, loss_types=_loss_types(), options=OPTIONS,
                           check_options=check_options, recreate_on_loss=False, in_flight=in_flight,
                           trusted_only=("setup", "additional"))
