"""Against a real Dask scheduler: `dask scheduler` and `dask worker` processes on 127.0.0.1, reached
by `gtl run --scheduler tcp://127.0.0.1:PORT` (which implies `--executor dask`). A worker process
killed mid-run (and another started), a scheduler that goes away (one clear error; a new scheduler
resumes the run). Swing-up shards; every task solved exactly once."""
from __future__ import annotations

import subprocess
import sys

import pytest

from storage import RunDir
from tests.cluster_fixtures import (ROOT, TRAIN, check_run, cli_module, dask_cluster,  # noqa: F401 - a fixture
                                    gtl, logs_on_failure, wait_for)

pytestmark = pytest.mark.slow


def _config(tiny_config, n_tasks, shard_size=4):
    return tiny_config(gtl={"n_tasks": n_tasks, "shard_size": shard_size}, training=TRAIN, execution={"executor": "local", "workers": 2})


def _start(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", cli_module(), *map(str, args)], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)


def _recorded(run_dir) -> int:
    try:
        return len(RunDir(run_dir).shards(0, "trajectories"))
    except Exception:  # noqa: BLE001 - not created yet, or mid-write
        return 0


def test_killed_worker_then_lost_scheduler_every_task_once(tmp_path, tiny_config, dask_cluster):
    """One run: a worker process SIGKILLed mid-shard and a new one started (the scheduler reschedules its
    shard); then the scheduler SIGKILLed mid-run: one clear error; a new scheduler and workers, and
    `gtl iteration --scheduler NEW` resumes. Every task exactly once (one run: CI time)."""
    cfg_path, _ = _config(tiny_config, 48)
    run_dir = tmp_path / "run"
    old = dask_cluster.address
    with logs_on_failure(dask_cluster.folder):
        proc = _start("run", "--config", cfg_path, "--run-dir", run_dir, "--scheduler", old, "--no-progress")
        busy = wait_for(lambda: dask_cluster.busy() or proc.poll() is not None, 120, "a worker running a shard")
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        dask_cluster.stop(dask_cluster.workers[busy[0]])  # SIGKILL mid-shard; no nanny: gone for good
        dask_cluster.start_worker()
        wait_for(lambda: (_recorded(run_dir) >= 2 and dask_cluster.busy()) or proc.poll() is not None, 120,
                 "shards recorded while others run")
        dask_cluster.stop(dask_cluster.scheduler)  # SIGKILL mid-run, a shard in flight
        _, err = proc.communicate(timeout=60)
        assert proc.returncode != 0, err[-3000:]
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert lines and f"lost the Dask scheduler at {old}" in lines[-1] and "--scheduler" in lines[-1], err
        assert sum("lost the Dask scheduler" in ln for ln in lines) == 1, err
        assert 2 <= _recorded(run_dir) < 12
        for w in dask_cluster.workers:  # they only ever try to reconnect to the old address
            dask_cluster.stop(w)
        new = dask_cluster.start_scheduler()
        dask_cluster.start_worker()
        dask_cluster.start_worker()
        dask_cluster.wait_workers(2)
        resumed = gtl("iteration", "--config", cfg_path, "--run-dir", run_dir, "--scheduler", new, "--no-progress")
        assert "iteration 0" in resumed.stdout
        assert check_run(run_dir).size == 48
