"""A real single-node Slurm and a real Dask scheduler for the tests (tests/test_real_slurm.py,
tests/test_real_dask.py). Nothing is faked: without Slurm the Slurm tests skip and say why.

The Slurm is the one `.ci/slurm-single-node` installs and starts (as root, with apt-get; `.ci/run` runs
it); the fixture runs that script too, without installing anything, so a machine where it was
installed once gets its daemons back.
The Dask cluster is `dask scheduler` and `dask worker` processes on 127.0.0.1 only.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from storage import RunDir, read_task_shard, read_trajectory_shard, summarize

ROOT = Path(__file__).resolve().parent.parent
SLURM_SCRIPT = ROOT / ".ci" / "slurm-single-node"
SLURM_LOGS = (Path("/var/log/slurm/slurmctld.log"), Path("/var/log/slurm/slurmd.log"))
LOOPBACK = "127.0.0.1"
# cheap runs: the swing-up at 30 intervals, a training budget of a few steps
TRAIN = {"epochs": 1, "steps": 4, "eval_every": 2, "batch_size": 8, "patience": 0}


def cli_module() -> str:
    """The command line's module (it moved from gtl_pipeline/ to orchestrator/, issue 18)."""
    import importlib.util

    return "orchestrator.cli" if importlib.util.find_spec("orchestrator.cli") else "gtl_pipeline.cli"


def gtl(*args, check=True, env=None, timeout=240):
    proc = subprocess.run([sys.executable, "-m", cli_module(), *map(str, args)], capture_output=True,
                          text=True, env=env, timeout=timeout, cwd=ROOT)
    if check:
        assert proc.returncode == 0, f"gtl {' '.join(map(str, args))} -> {proc.returncode}\n{proc.stderr[-3000:]}"
    return proc


def check_run(run_dir: Path, k: int = 0) -> np.ndarray:
    """Every task id exactly once, every shard recorded and checksummed; returns the solved ids."""
    rd = RunDir(run_dir)
    task_ids = np.concatenate([read_task_shard(p)[1].task_id for p in sorted(rd.tasks_dir(k).glob("shard_*.parquet"))])
    solved = np.concatenate([read_trajectory_shard(p)[1].task_id
                             for p in sorted(rd.trajectories_dir(k).glob("shard_*.parquet"))])
    assert len(solved) == len(task_ids) == len(np.unique(solved)), "a task was solved twice or not at all"
    np.testing.assert_array_equal(np.sort(solved), np.sort(task_ids))
    recorded = rd.shards(k, "trajectories")
    assert len(recorded) == len(list(rd.trajectories_dir(k).glob("shard_*.parquet")))
    assert len(rd.shards(k, "mcap")) == len(recorded)
    for rel in recorded:
        rd.verify(rd.root / rel)
    checks = summarize(run_dir)["checksums"]
    assert checks["mismatched"] == [] and checks["unrecorded"] == []
    return solved


def shard_jobs(run_dir: Path, cfg_path: Path, n_tasks: int, shard_size: int):
    """A run with iteration 0's task shards written, and one ShardJob per shard: (run, out, jobs)."""
    from orchestrator.dispatch import ShardJob
    from orchestrator.sampling import sample_tasks

    try:
        from orchestrator.run import open_run
        from orchestrator.tasks import TaskSet, write_tasks
    except ImportError:  # before issue 18 split stages.py
        from orchestrator.run import open_run
        from orchestrator.tasks import TaskSet, write_tasks
    run = open_run(run_dir, cfg_path, show_progress=False)
    shards = write_tasks(run, run.rd.shards_of(0, "tasks"), TaskSet(*sample_tasks(run.problem.task_space, n_tasks, 0, 0)), 0)
    out = run.rd.shards_of(0, "trajectories")
    return run, out, [ShardJob(i, str(s), str(out.path(i)), shard_size) for i, s in enumerate(shards)]


def free_port() -> int:
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def _tail(path: Path, n: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError as exc:
        return f"(unreadable: {exc})"


@contextlib.contextmanager
def logs_on_failure(*paths):
    """A failing test names the logs to read (and shows their last lines)."""
    try:
        yield
    except BaseException as exc:
        files = []
        for p in paths:
            p = Path(p)
            files += sorted(p.rglob("*.err")) + sorted(p.rglob("*.out")) + sorted(p.rglob("*.log")) if p.is_dir() else [p]
        report = "\n".join(f"--- {f}\n{_tail(f)}" for f in files[-12:])
        raise AssertionError(f"{exc}\nlogs: {', '.join(map(str, paths))}\n{report}") from exc


# ------------------------------------------------------------------------------- Slurm
def _slurm_up() -> str | None:
    """None when a Slurm node answers, else why not."""
    if shutil.which("sbatch") is None:
        return "no Slurm here (sbatch not found); .ci/slurm-single-node installs one as root with apt-get"
    try:
        states = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True, timeout=20).stdout
    except (OSError, subprocess.SubprocessError) as exc:
        return f"sinfo failed: {exc}"
    # a node finishing a cancelled job is 'completing': up (restarting the daemons then would drain it)
    if not any(s.strip() in ("idle", "mixed", "allocated", "completing") for s in states.splitlines()):
        return f"no Slurm node is up (sinfo: {states.strip() or 'nothing'}; logs {', '.join(map(str, SLURM_LOGS))})"
    return None


@pytest.fixture(scope="session")
def slurm():
    """A running single-node Slurm, or a skip with the reason."""
    reason = _slurm_up()
    if reason is not None and os.geteuid() == 0 and SLURM_SCRIPT.exists():
        out = subprocess.run([str(SLURM_SCRIPT)], capture_output=True, text=True, timeout=120,
                             env={**os.environ, "GTL_SLURM_NO_INSTALL": "1"})  # start an installed one only
        reason = _slurm_up()
        if reason is not None:
            reason += f" ({out.stdout.strip()})"
    if reason is not None:
        pytest.skip(reason)
    return SLURM_LOGS


def squeue_states() -> dict[str, str]:
    """job id (12_3 for an array element) -> state, for this user's jobs."""
    out = subprocess.run(["squeue", "--noheader", "--states=all", "--me", "--format=%i|%T"], capture_output=True,
                         text=True, timeout=20).stdout
    return dict(line.split("|", 1) for line in out.split() if "|" in line)


def wait_for(predicate, timeout: float, what: str, step: float = 0.2):
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


def slow_first_attempt(task_shard, output, problem_config, warm_from_targets):
    """The real solve_shard, after sleeping on a shard's first attempt when its name is listed in
    GTL_TEST_SLOW_SHARDS (so that a test can cancel it, or let it reach its time limit)."""
    from workers.solve_shard import solve_shard

    name = Path(task_shard).name
    marker = Path(output).with_name(f".{Path(output).name}.attempted")
    if name in os.environ.get("GTL_TEST_SLOW_SHARDS", "").split(",") and not marker.exists():
        marker.parent.mkdir(parents=True, exist_ok=True)
        job = os.environ.get("SLURM_ARRAY_JOB_ID"), os.environ.get("SLURM_ARRAY_TASK_ID")
        marker.write_text(f"{job[0]}_{job[1]}" if all(job) else os.environ.get("SLURM_JOB_ID", str(os.getpid())))
        time.sleep(float(os.environ.get("GTL_TEST_SLOW_S", "120")))
    return solve_shard(task_shard, output, problem_config, warm_from_targets)


# ------------------------------------------------------------------------------- Dask
def _spawn(args, log: Path) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    with open(log, "ab") as fh:
        return subprocess.Popen(args, stdout=fh, stderr=subprocess.STDOUT, cwd=ROOT, env=env, start_new_session=True)


def _dask_bin() -> str:
    exe = Path(sys.executable).with_name("dask")
    return str(exe) if exe.exists() else "dask"


class DaskCluster:
    """`dask scheduler` and `dask worker` processes on 127.0.0.1, stopped by the fixture."""

    def __init__(self, folder: Path):
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        self.scheduler: subprocess.Popen | None = None
        self.workers: list[subprocess.Popen] = []
        self.address = ""

    def start_scheduler(self) -> str:
        port = free_port()
        self.address = f"tcp://{LOOPBACK}:{port}"
        self.scheduler = _spawn([_dask_bin(), "scheduler", "--host", LOOPBACK, "--port", str(port),
                                 "--no-dashboard", "--no-show"], self.folder / f"scheduler_{port}.log")
        wait_for(lambda: _listening(port), 60, f"the Dask scheduler on {self.address}")
        return self.address

    def start_worker(self) -> subprocess.Popen:
        """One single-threaded worker without a nanny: killing it loses it for good."""
        n = len(self.workers)
        w = _spawn([_dask_bin(), "worker", self.address, "--nthreads", "1", "--nworkers", "1", "--no-nanny",
                    "--host", LOOPBACK, "--no-dashboard", "--local-directory", str(self.folder / f"w{n}"),
                    "--name", f"w{n}"], self.folder / f"worker_{n}.log")
        self.workers.append(w)
        return w

    def wait_workers(self, n: int, timeout: float = 60) -> None:
        from distributed import Client

        with Client(self.address, timeout=20, set_as_default=False) as c:
            c.wait_for_workers(n, timeout=timeout)

    def busy(self) -> list[int]:
        """Indices (into self.workers) of the workers running a task right now."""
        from distributed import Client

        with Client(self.address, timeout=20, set_as_default=False) as c:
            names = {a: w["name"] for a, w in c.scheduler_info()["workers"].items()}
            return sorted(int(str(names[a])[1:]) for a, keys in c.processing().items() if keys and a in names)

    def stop(self, proc: subprocess.Popen | None, sig=signal.SIGKILL) -> None:
        """Signal the process (its own session: nothing else) and reap it; SIGKILL after 5 s."""
        if proc is not None and proc.poll() is None:
            os.killpg(proc.pid, sig)
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:  # a worker whose scheduler is gone keeps trying to reconnect
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)

    def close(self) -> None:
        for w in self.workers:
            self.stop(w, signal.SIGTERM)
        self.stop(self.scheduler, signal.SIGTERM)


def _listening(port: int) -> bool:
    try:
        socket.create_connection((LOOPBACK, port), timeout=1).close()
        return True
    except OSError:
        return False


@pytest.fixture
def dask_cluster(tmp_path):
    """A scheduler and two workers on 127.0.0.1 (more can be started; all are stopped afterwards)."""
    if shutil.which(_dask_bin()) is None and not Path(_dask_bin()).exists():
        pytest.skip("no `dask` command (pip install distributed)")
    cluster = DaskCluster(tmp_path / "dask")
    try:
        cluster.start_scheduler()
        cluster.start_worker()
        cluster.start_worker()
        cluster.wait_workers(2)
        yield cluster
    finally:
        cluster.close()
