"""'dask': shards as tasks of a Dask cluster (a running scheduler, dask-jobqueue on a batch system, or a
LocalCluster on this machine).

`execution.options`:
- `scheduler: tcp://host:8786` (or `scheduler_file: path`): connect to a running scheduler; its
  workers are the cluster's (`execution.workers` is not used).
- `jobqueue: {kind: slurm, cores: 16, memory: 64GB, queue: normal, walltime: "02:00:00", ...}`: start a
  dask-jobqueue cluster (SLURMCluster, PBSCluster, ...; every other key is passed to it), scaled to
  `execution.workers` single-threaded workers, or adaptively with `adapt: {minimum: 0, maximum: 64}`.
- neither: a LocalCluster of `execution.workers` (0: one per core) single-threaded worker processes.

One thread per worker (Ipopt + MUMPS is not thread-safe; jobqueue jobs get `processes = cores`). The
scheduler reschedules the shards of a lost worker by itself; a shard that was on
`allowed_failures + 1` dying workers fails with `distributed.KilledWorker`: this backend's worker
loss, which the dispatcher resends once more. Workers must see the run directory at the same path
(a shared filesystem): they write their shards there and return only a small report.
"""
from __future__ import annotations

import logging
import os
import socket
import threading
import uuid
from concurrent.futures import CancelledError, Executor, Future

from gtl_pipeline.checks import ConfigError, check, check_float, check_int, check_mapping

from .base import WORKER_ENV, BackendSpec, settle

OPTIONS = {
    "scheduler": "address of a running Dask scheduler (tcp://host:8786); also `gtl run --scheduler`",
    "scheduler_file": "scheduler file written by `dask scheduler --scheduler-file` (instead of an address)",
    "jobqueue": "start a dask-jobqueue cluster: {kind: slurm|pbs|sge|lsf|oar|htcondor|moab, cores, memory, "
                "queue, walltime, ...} (other keys go to the cluster class)",
    "adapt": "scale adaptively: {minimum: workers, maximum: workers} (jobqueue or local cluster)",
    "memory_limit": "memory limit of each local worker (e.g. '4GB'; default: Dask's share of the machine)",
    "dashboard_address": "serve the Dask dashboard of a cluster started here (e.g. ':8787'; default: none)",
    "connect_timeout_s": "seconds to wait for the scheduler (default 10)",
    "allowed_failures": "how many dying workers a shard may take down before it fails as KilledWorker "
                        "(clusters started here; default 3)",
}
JOBQUEUE_KINDS = {"slurm": "SLURMCluster", "pbs": "PBSCluster", "sge": "SGECluster", "lsf": "LSFCluster",
                  "oar": "OARCluster", "htcondor": "HTCondorCluster", "moab": "MoabCluster"}


def _killed_worker_type() -> tuple[type[BaseException], ...]:
    try:
        from distributed import KilledWorker
    except ImportError:  # dask not installed: check_options says so before this matters
        return ()
    return (KilledWorker,)


def _need(module: str, package: str, field: str) -> None:
    import importlib.util

    if importlib.util.find_spec(module) is None:
        raise ConfigError(f"{field}: needs the Python package {package!r} (pip install {package})")


def _host_port(address: str) -> tuple[str, int] | None:
    """(host, port) of a tcp/tls scheduler address, None for other transports (not probed)."""
    scheme, sep, rest = address.partition("://")
    if not sep:
        scheme, rest = "tcp", address
    if scheme not in ("tcp", "tls"):
        return None
    host, sep, port = rest.rpartition(":")
    if not sep:
        host, port = rest, "8786"
    host = host.strip("[]")
    if not host or not port.isdigit():
        raise ConfigError(f"execution.options.scheduler: {address!r} is not a scheduler address (tcp://host:port)")
    return host, int(port)


def _probe(address: str, timeout: float) -> None:
    """Fail fast, with the field named, when nothing listens at the scheduler's address."""
    hp = _host_port(address)
    if hp is None:
        return
    try:
        socket.create_connection(hp, timeout=min(timeout, 5.0)).close()
    except OSError as exc:
        raise ConfigError(f"execution.options.scheduler: no Dask scheduler reachable at {address} "
                          f"({exc.strerror or exc}); start one (`dask scheduler`) or fix the address") from None


def _jobqueue_keys(kind: str) -> set[str]:
    import inspect

    import dask
    import dask_jobqueue  # noqa: F401 - registers the jobqueue config defaults

    cls = getattr(dask_jobqueue, JOBQUEUE_KINDS[kind])
    keys = {k.replace("-", "_") for k in dask.config.get(f"jobqueue.{kind}", {})}
    for fn in (cls.__init__, cls.job_cls.__init__):
        keys |= {p for p in inspect.signature(fn).parameters if p not in ("self", "kwargs", "job_kwargs")}
    return keys - {"scheduler", "loop", "asynchronous", "job_cls", "n_workers"}


def check_options(options: dict) -> None:
    _need("distributed", "distributed", "execution.executor")
    given = [k for k in ("scheduler", "scheduler_file", "jobqueue") if options.get(k) is not None]
    if len(given) > 1:
        raise ConfigError(f"execution.options.{given[1]}: give one of scheduler, scheduler_file, jobqueue "
                          f"(got {', '.join(given)})")
    timeout = 10.0
    if options.get("connect_timeout_s") is not None:
        timeout = check_float("execution.options.connect_timeout_s", options["connect_timeout_s"], 0.0,
                              low_open=True)
    if options.get("allowed_failures") is not None:
        check_int("execution.options.allowed_failures", options["allowed_failures"], 0, 100)
    for key in ("scheduler", "scheduler_file", "memory_limit", "dashboard_address"):
        value = options.get(key)
        if value is not None:
            check(isinstance(value, str) and bool(value.strip()), f"execution.options.{key}",
                  f"must be a non-empty string, got {value!r}")
    if options.get("memory_limit") is not None and (options.get("scheduler") or options.get("scheduler_file")):
        raise ConfigError("execution.options.memory_limit: only for a cluster started here, not with a scheduler")
    if options.get("scheduler_file") is not None and not os.path.isfile(options["scheduler_file"]):
        raise ConfigError(f"execution.options.scheduler_file: no such file {options['scheduler_file']!r}")
    if options.get("adapt") is not None:
        adapt = check_mapping("execution.options.adapt", options["adapt"])
        unknown = sorted(set(adapt) - {"minimum", "maximum"})
        if unknown:
            raise ConfigError(f"execution.options.adapt.{unknown[0]}: unknown key (allowed: minimum, maximum)")
        lo = check_int("execution.options.adapt.minimum", adapt.get("minimum", 0), 0)
        hi = check_int("execution.options.adapt.maximum", adapt.get("maximum", max(lo, 1)), 1)
        check(lo <= hi, "execution.options.adapt", f"minimum ({lo}) > maximum ({hi})")
        if options.get("scheduler") or options.get("scheduler_file"):
            raise ConfigError("execution.options.adapt: only for a cluster started here (jobqueue or local), "
                              "not with a scheduler")
    if options.get("jobqueue") is not None:
        jq = check_mapping("execution.options.jobqueue", options["jobqueue"])
        kind = jq.get("kind")
        if kind not in JOBQUEUE_KINDS:
            raise ConfigError(f"execution.options.jobqueue.kind: must be one of {', '.join(JOBQUEUE_KINDS)}, "
                              f"got {kind!r}")
        _need("dask_jobqueue", "dask-jobqueue", "execution.options.jobqueue")
        allowed = _jobqueue_keys(kind)
        unknown = sorted(set(jq) - allowed - {"kind"})
        if unknown:
            raise ConfigError(f"execution.options.jobqueue.{unknown[0]}: unknown key for dask-jobqueue's "
                              f"{JOBQUEUE_KINDS[kind]} (allowed: {', '.join(sorted(allowed))})")
        if jq.get("cores") is not None:
            check_int("execution.options.jobqueue.cores", jq["cores"], 1)
    if options.get("scheduler") is not None:
        _probe(options["scheduler"], timeout)


class SchedulerLost(RuntimeError):
    """The client lost its scheduler: no shard in flight can land any more (the dispatcher stops at
    once with this one error; the shards already recorded stay, a re-run with a scheduler resumes)."""

    stops_dispatch = True


START_TOPIC = "gtl-shard-started"
PROJECT_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


class ProjectPath:
    """Worker plugin: the project's top-level packages win over same-named folders on a worker's path.

    A Dask worker puts its local directory on sys.path, and that directory holds a `storage` spill
    folder, which an editable install's import hook loses to (it is found first, as a namespace
    package). Put the project root first and forget such a namespace module."""

    name = "gtl-project-path"

    def __init__(self, root: str = PROJECT_ROOT):
        self.root = root

    def setup(self, worker=None):
        import sys

        if os.path.isfile(os.path.join(self.root, "storage", "__init__.py")):
            if self.root in sys.path:
                sys.path.remove(self.root)
            sys.path.insert(0, self.root)
        for name in ("storage", "workers", "orchestrator", "gtl_pipeline"):
            mod = sys.modules.get(name)
            if mod is not None and getattr(mod, "__file__", None) is None:  # a namespace package: not ours
                del sys.modules[name]

    def teardown(self, worker=None):
        pass


def _reporting_start(token: str, fn, /, *args, **kwargs):
    """Runs on the worker: tell the client that this task has started, then run it."""
    try:
        from distributed import get_worker

        get_worker().log_event(START_TOPIC, token)
    except Exception:  # noqa: BLE001 - not on a worker, or the event could not be sent: only the clock is late
        pass
    return fn(*args, **kwargs)


def _worker_plugin():
    from distributed.diagnostics.plugin import WorkerPlugin

    return type("GTLProjectPath", (ProjectPath, WorkerPlugin), {})()


class DaskExecutor(Executor):
    """A `concurrent.futures.Executor` over a distributed Client (and the cluster it started).

    Unlike `Client.get_executor()`, its futures turn running when a worker starts the task (the task
    sends an event: the dispatcher's shard timeout counts from there, not from a queue), every
    submission is a new task (pure=False), and shutdown closes the client and the cluster started for it."""

    def __init__(self, client, cluster=None):
        self.client, self.cluster = client, cluster
        self.address = getattr(client.scheduler, "address", None) or "?"
        self._pending: dict[str, tuple[Future, object]] = {}  # dask key -> (cf future, dask future)
        self._lock = threading.Lock()
        self._closed = False
        client.subscribe_topic(START_TOPIC, self._started)
        client.register_plugin(_worker_plugin(), name=ProjectPath.name)

    def submit(self, fn, /, *args, **kwargs) -> Future:
        if self._closed:
            raise RuntimeError("cannot schedule new futures after shutdown")
        key = f"{getattr(fn, '__name__', 'task')}-{uuid.uuid4().hex}"
        cf: Future = Future()
        with self._lock:
            self._pending[key] = (cf, None)
        dfut = self.client.submit(_reporting_start, key, fn, *args, key=key, pure=False, **kwargs)
        with self._lock:
            if key in self._pending:
                self._pending[key] = (cf, dfut)
        dfut.add_done_callback(lambda d, cf=cf: self._land(d, cf))
        return cf

    def _started(self, event) -> None:
        _, key = event
        with self._lock:
            entry = self._pending.get(key)
        if entry is not None and not entry[0].done():
            settle(entry[0].set_running_or_notify_cancel)

    def _land(self, dfut, cf: Future) -> None:
        with self._lock:
            self._pending.pop(dfut.key, None)
        try:
            result = dfut.result()
        except CancelledError as exc:
            if getattr(exc, "reason", None) == "scheduler-connection-lost" and not self._closed:
                settle(cf.set_exception, SchedulerLost(
                    f"lost the Dask scheduler at {self.address} (connection closed); the shards that landed are "
                    f"recorded: start a scheduler and re-run with --scheduler ADDRESS to solve the others"))
            elif not cf.cancel():
                settle(cf.set_exception, CancelledError(f"task {dfut.key} was cancelled"))
            else:
                settle(cf.set_running_or_notify_cancel)
        except BaseException as exc:  # noqa: BLE001 - delivered through the future
            settle(cf.set_exception, exc)
        else:
            settle(cf.set_result, result)

    def _workers_of(self, keys) -> list[str]:
        keys = set(keys)
        try:
            return [w for w, ks in self.client.processing().items() if keys & set(ks)]
        except Exception:  # noqa: BLE001
            return []

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        if self._closed:
            return
        self._closed = True
        with self._lock:
            left = [(k, d) for k, (_, d) in self._pending.items() if d is not None]
        try:
            if left and (cancel_futures or not wait):
                if not wait and self.cluster is None:
                    # a shard nobody waits for is stuck on a worker of someone else's cluster: restart that
                    # worker (its nanny starts a fresh one); a cluster started here is closed below anyway
                    busy = self._workers_of(k for k, _ in left)
                    if busy:
                        try:
                            self.client.restart_workers(busy, timeout=30)
                        except Exception as exc:  # noqa: BLE001 - best effort
                            logging.getLogger(__name__).warning("could not restart Dask workers %s: %s", busy, exc)
                self.client.cancel([d for _, d in left], force=True)
            elif left and wait:
                from distributed import wait as dwait

                dwait([d for _, d in left])
        finally:
            self.client.close()
            if self.cluster is not None:
                self.cluster.close()


def _connect(address=None, scheduler_file=None, timeout=10.0):
    from distributed import Client

    where = address or scheduler_file
    field = "scheduler" if address else "scheduler_file"
    try:
        return Client(address, scheduler_file=scheduler_file, timeout=timeout, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        first = (str(exc).splitlines() or [type(exc).__name__])[0]
        raise ConfigError(f"execution.options.{field}: cannot connect to the Dask scheduler at {where} "
                          f"within {timeout:g} s ({first})") from None


def jobqueue_cluster(options: dict):
    """The dask-jobqueue cluster of `options['jobqueue']`, not scaled yet (no job submitted)."""
    import dask_jobqueue

    jq = dict(options["jobqueue"])
    cls = getattr(dask_jobqueue, JOBQUEUE_KINDS[jq.pop("kind")])
    if jq.get("cores") is not None:
        jq.setdefault("processes", jq["cores"])  # single-threaded workers
    prologue = [f"export {k}={v}" for k, v in WORKER_ENV.items()]
    jq["job_script_prologue"] = [*prologue, *(jq.get("job_script_prologue") or [])]
    jq.setdefault("dashboard_address", options.get("dashboard_address"))
    return cls(**jq)


def _start_cluster(workers: int, options: dict):
    import dask

    config = {"distributed.scheduler.allowed-failures": int(options.get("allowed_failures", 3)),
              # one task per single-threaded worker at a time: a task on a worker is a running task
              "distributed.scheduler.worker-saturation": 1.0}
    with dask.config.set(config):
        if options.get("jobqueue"):
            cluster = jobqueue_cluster(options)
        else:
            from distributed import LocalCluster

            adapt = options.get("adapt") or {}
            n = int(adapt.get("minimum", workers)) if adapt else workers
            kw = {"memory_limit": options["memory_limit"]} if options.get("memory_limit") else {}
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                   dashboard_address=options.get("dashboard_address"), env=dict(WORKER_ENV),
                                   silence_logs=logging.ERROR, **kw)
    if options.get("adapt"):
        a = options["adapt"]
        cluster.adapt(minimum=int(a.get("minimum", 0)), maximum=int(a.get("maximum", max(workers, 1))))
    elif options.get("jobqueue"):
        cluster.scale(n=workers)
    return cluster


def create(workers: int, options: dict) -> Executor:
    timeout = float(options.get("connect_timeout_s") or 10.0)
    if options.get("scheduler") or options.get("scheduler_file"):
        return DaskExecutor(_connect(options.get("scheduler"), options.get("scheduler_file"), timeout))
    cluster = _start_cluster(workers, options)
    try:
        client = _connect(cluster.scheduler_address, timeout=timeout)
    except BaseException:
        cluster.close()
        raise
    return DaskExecutor(client, cluster)


BACKEND_SPEC = BackendSpec(name="dask", factory=create, loss_types=_killed_worker_type(), options=OPTIONS,
                           check_options=check_options, recreate_on_loss=False,
                           trusted_only=("scheduler", "scheduler_file", "jobqueue"))
