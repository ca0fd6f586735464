"""Against a real Slurm (the single node `.ci/slurm-single-node` starts; skipped with the reason without
one): submitit job arrays through `gtl run`, the plain `gtl submit` script through `sbatch`, a
cancelled element, a job at its time limit, and an orchestrator killed while its jobs run.
Swing-up shards (cheap solves); every test checks that every task was solved exactly once."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from gtl_pipeline.config import ExecutionConfig
from orchestrator.dispatch import dispatch_shards
from orchestrator.executors import make_backend
from storage import RunDir, read_trajectory_shard
from tests.cluster_fixtures import (ROOT, TRAIN, check_run, cli_module, gtl, logs_on_failure, shard_jobs,
                                    slurm, squeue_states, wait_for)  # noqa: F401 - slurm is a fixture

pytestmark = pytest.mark.slow

SLURM = {"executor": "slurm", "workers": 2, "options": {"poll_s": 0.5, "time": 5}}


def _config(tiny_config, n_tasks=12, shard_size=4, execution=SLURM):
    return tiny_config(gtl={"n_tasks": n_tasks, "shard_size": shard_size}, training=TRAIN, execution=execution)



def _scancel_when_started(output, what: str):
    """In a thread: wait until the job solving `output` has written its id beside it (the
    `.attempted` marker of slow_first_attempt), check it runs, scancel it. Returns (thread, cancelled):
    cancelled gets the job id, or the exception that stopped the thread."""
    import threading

    cancelled = []

    def cancel():
        marker = output.with_name(f".{output.name}.attempted")
        wait_for(lambda: marker.exists() and marker.read_text(), 120, what)
        job = marker.read_text().strip()  # the array element (ARRAYID_TASKID) running that shard
        assert squeue_states().get(job) == "RUNNING", (job, squeue_states())
        subprocess.run(["scancel", job], check=True)
        cancelled.append(job)

    thread = threading.Thread(target=lambda: _catch(cancel, cancelled), daemon=True)
    thread.start()
    return thread, cancelled

def test_plain_submit_script_through_sbatch_completes_an_iteration(tmp_path, tiny_config, slurm):
    cfg_path, _ = _config(tiny_config, n_tasks=12, shard_size=6)  # two elements: one wave on the 2 CPUs
    run_dir = tmp_path / "run"
    with logs_on_failure(run_dir / "slurm_logs", *slurm):
        new = gtl("submit", "--config", cfg_path, "--run-dir", run_dir, "--print-script", "--time", 5, check=False)
        if new.returncode == 0:  # `gtl submit --config` creates the run (issue 20 item 1)
            k, script = 0, new.stdout
        else:  # before it: a local iteration creates the run, the array solves the next one
            gtl("iteration", "--config", cfg_path, "--run-dir", run_dir, "--executor", "local", "--no-progress")
            k = 1
            script = gtl("submit", "--print-script", "--run-dir", run_dir, "--time", 5, "--config", cfg_path).stdout
        path = tmp_path / "it.sbatch"
        path.write_text(script)
        sub = subprocess.run(["sbatch", "--wait", str(path)], capture_output=True, text=True, timeout=240, cwd=ROOT)
        assert sub.returncode == 0, sub.stdout + sub.stderr
        check_run(run_dir, k)  # every element solved and recorded its own shard
        proc = gtl("iteration", "--run-dir", run_dir, "--executor", "serial", "--no-progress")
        assert f"iteration {k}" in proc.stdout  # the orchestrator found them solved, trained and published
        assert RunDir(run_dir).load()["iterations"][str(k)]["state"] == "done"


def test_a_cancelled_element_is_resent_and_a_timed_out_one_requeued(tmp_path, tiny_config, slurm, monkeypatch,
                                                                      capfd):
    """Shard 1 is cancelled with scancel while it runs: reported, resent, solved. Shard 2 outlives its
    --time (1 minute; submitit asks for the USR2 warning 90 s before the end, i.e. at once): submitit
    requeues it, the requeued job solves it. The sleep on their first attempt is the only stand-in."""
    cfg_path, _ = _config(tiny_config, n_tasks=12, shard_size=3, execution={"executor": "serial"})
    ctx, out, jobs = shard_jobs(tmp_path / "run", cfg_path, 12, 3)
    logs = tmp_path / "logs"
    monkeypatch.setenv("GTL_TEST_SLOW_SHARDS", "shard_00001.parquet,shard_00002.parquet")
    monkeypatch.chdir(ROOT)  # the jobs import tests.cluster_fixtures from their working directory
    backend = make_backend(ExecutionConfig(executor="slurm", workers=2,
                                           options={"time": 1, "poll_s": 0.5, "folder": str(logs)}))
    from tests.cluster_fixtures import slow_first_attempt

    thread, cancelled = _scancel_when_started(out.path(1), "shard 1's job to start")
    landed = []
    with logs_on_failure(logs, *slurm):
        dispatch_shards(backend, jobs, ctx.cfg.problem, lambda j, r: (out.record(r["output"], r["rows"]),
                                                                     landed.append(j.index)),
                        show_progress=False, worker_fn=slow_first_attempt)
        thread.join(5)
        assert cancelled and not isinstance(cancelled[0], BaseException), cancelled
        assert sorted(landed) == [0, 1, 2, 3]
        ids = np.concatenate([read_trajectory_shard(out.path(i))[1].task_id for i in range(4)])
        assert len(ids) == 12 == len(np.unique(ids))
        err = capfd.readouterr().err
        assert f"slurm: job {cancelled[0]} ended without a result (state CANCELLED)" in err, err
        assert "resent" in err and "_2 ended" not in err  # the timed-out one was requeued, not lost
        log2 = "\n".join(p.read_text() for p in logs.rglob("*_2_0_log.err"))
        assert "Caught signal SIGUSR2" in log2 and "timed-out" in log2, log2[-2000:]
        info = subprocess.run(["scontrol", "show", "job", cancelled[0].split("_")[0] + "_2"], capture_output=True,
                              text=True).stdout
        assert re.search(r"Restarts=[1-9]", info), info  # Slurm requeued that element


def _catch(fn, sink):
    try:
        fn()
    except BaseException as exc:  # noqa: BLE001 - reported by the test's assertion
        sink.append(exc)


def test_orchestrator_killed_while_jobs_run_resumes_without_duplicates(tmp_path, tiny_config, slurm):
    """`gtl iteration --executor slurm` submits one job array; SIGKILLed while its jobs run, the jobs
    go on; the next `gtl iteration` cancels them, solves what is not recorded as one new array, every
    task exactly once (this is also the test of `--executor slurm` completing an iteration)."""
    cfg_path, _ = _config(tiny_config, n_tasks=12, shard_size=4)  # 3 elements: one waits while two run
    run_dir, logs = tmp_path / "run", tmp_path / "run" / "slurm_logs"
    with logs_on_failure(logs, *slurm):
        proc = subprocess.Popen([sys.executable, "-m", cli_module(), "iteration", "--config", str(cfg_path),
                                 "--run-dir", str(run_dir), "--executor", "slurm", "--no-progress"], cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        try:
            wait_for(lambda: (logs / "jobs_in_flight.txt").exists()
                     and any(s == "RUNNING" for s in squeue_states().values()), 120, "the array to run")
            os.killpg(proc.pid, signal.SIGKILL)  # no clean-up: the array goes on without its orchestrator
            proc.wait(10)
        finally:
            if proc.poll() is None:
                proc.kill()
        left = (logs / "jobs_in_flight.txt").read_text().split()
        assert len(left) == 3 and len(list(logs.glob("*_submission.sh"))) == 1
        resumed = gtl("iteration", "--config", cfg_path, "--run-dir", run_dir, "--executor", "slurm")
        assert "iteration 0" in resumed.stdout
        assert check_run(run_dir).size == 12
        states = squeue_states()
        assert not [j for j in left if states.get(j) in ("RUNNING", "PENDING")]  # none outlived the resume
        if "cancelled" in resumed.stderr:  # some were still queued: cancelled, their shards solved again
            assert re.search(r"slurm: cancelled \d+ job\(s\) left running by an earlier orchestrator", resumed.stderr)
        arrays = sorted(logs.glob("*_submission.sh"), key=lambda p: int(p.name.split("_")[0]))
        assert len(arrays) <= 2 and all("#SBATCH --array=0-" in a.read_text() or "--array" not in a.read_text()
                                        for a in arrays)
        assert "sacct" not in resumed.stderr  # no accounting on this node: states from squeue, quietly
        assert re.search(r"iter 0 solve: 12/12 tasks .*; first solve on a fresh worker [\d.]+ s \(mean of \d+\), "
                         r"the others [\d.]+ s", resumed.stderr), resumed.stderr[-2000:]


# ------------------------------------------------------------------------------- pull mode
PULL = {"executor": "slurm", "workers": 2, "options": {"poll_s": 0.5, "time": 5, "pull": True}}


def test_pull_mode_runs_an_iteration_with_fewer_jobs_than_shards(tmp_path, tiny_config, slurm):
    """`pull: true`: 6 shards, 2 workers -> one array of 2 elements, each solving shards until none is
    left (one NLP build each); every task exactly once, every shard recorded and reported."""
    cfg_path, _ = _config(tiny_config, n_tasks=12, shard_size=2, execution=PULL)
    run_dir, logs = tmp_path / "run", tmp_path / "run" / "slurm_logs"
    with logs_on_failure(logs, *slurm):
        proc = gtl("iteration", "--config", cfg_path, "--run-dir", run_dir)
        assert "iteration 0" in proc.stdout
        assert check_run(run_dir).size == 12
        arrays = list(logs.glob("*_submission.sh"))
        assert len(arrays) == 1 and "#SBATCH --array=0-1" in arrays[0].read_text(), [a.name for a in arrays]
        assert len(RunDir(run_dir).shards(0, "trajectories")) == 6  # 6 shards from 2 jobs
        m = re.search(r"iter 0 solve: 12/12 tasks .*; first solve on a fresh worker [\d.]+ s \(mean of (\d+)\)",
                      proc.stderr)
        assert m and 1 <= int(m.group(1)) <= 2, proc.stderr[-2000:]  # one fresh worker per element, not per shard
        assert not list((logs / "pull").glob("*")) and not (logs / "jobs_in_flight.txt").exists()
        assert "sacct" not in proc.stderr and "worker loss" not in proc.stderr


def test_pull_mode_a_cancelled_element_s_shards_are_finished_by_the_resend(tmp_path, tiny_config, slurm,
                                                                          monkeypatch, capfd):
    """The element solving shard 1 (slowed on its first attempt) is cancelled with scancel; the other
    element solves what is left; once both have ended, shard 1 (its claim stale) is resent as a new
    pull array and solved there: every task exactly once."""
    cfg_path, _ = _config(tiny_config, n_tasks=12, shard_size=3, execution={"executor": "serial"})
    ctx, out, jobs = shard_jobs(tmp_path / "run", cfg_path, 12, 3)
    logs = tmp_path / "logs"
    monkeypatch.setenv("GTL_TEST_SLOW_SHARDS", "shard_00001.parquet")
    monkeypatch.chdir(ROOT)  # the jobs import tests.cluster_fixtures from their working directory
    backend = make_backend(ExecutionConfig(executor="slurm", workers=2,
                                           options={"time": 5, "poll_s": 0.5, "folder": str(logs), "pull": True}))
    from tests.cluster_fixtures import slow_first_attempt

    thread, cancelled = _scancel_when_started(out.path(1), "shard 1's element to start it")
    landed = []
    with logs_on_failure(logs, *slurm):
        reports = dispatch_shards(backend, jobs, ctx.cfg.problem, lambda j, r: landed.append(j.index),
                                  show_progress=False, worker_fn=slow_first_attempt)
        thread.join(5)
        assert cancelled and not isinstance(cancelled[0], BaseException), cancelled
        assert sorted(landed) == [0, 1, 2, 3] and len(reports) == 4
        assert check_run(tmp_path / "run").size == 12  # the elements recorded their shards themselves
        err = capfd.readouterr().err
        assert f"slurm: pull element {cancelled[0]} ended without a result" in err, err
        assert re.search(rf"shard 1 of pull array \S+ was left unfinished \(claimed by element {cancelled[0]}\)", err), err
        arrays = sorted(logs.glob("*_submission.sh"), key=lambda p: int(p.name.split("_")[0]))
        assert len(arrays) == 2, [a.name for a in arrays]  # the pull array, then the resend (one element)
        assert "#SBATCH --array=0-1" in arrays[0].read_text() and "--array" not in arrays[1].read_text()
        assert not list((logs / "pull").glob("*"))  # every submission's claims removed once it ended


def test_pull_mode_orchestrator_killed_mid_array_resumes_without_duplicates(tmp_path, tiny_config, slurm):
    """Pull mode, `gtl iteration` SIGKILLed once its elements have recorded a first shard: they go on
    (recording what they finish themselves); the next `gtl iteration` cancels those still running,
    keeps every shard they recorded (not solved again) and solves the rest: every task exactly once."""
    cfg_path, _ = _config(tiny_config, n_tasks=24, shard_size=2, execution=PULL)
    run_dir, logs = tmp_path / "run", tmp_path / "run" / "slurm_logs"

    def recorded() -> dict:
        try:
            return RunDir(run_dir).shards(0, "trajectories")
        except Exception:  # noqa: BLE001 - not created yet, or mid-write
            return {}

    with logs_on_failure(logs, *slurm):
        proc = subprocess.Popen([sys.executable, "-m", cli_module(), "iteration", "--config", str(cfg_path),
                                 "--run-dir", str(run_dir), "--no-progress"], cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        try:
            wait_for(lambda: (logs / "jobs_in_flight.txt").exists() and recorded(), 120, "a first shard recorded",
                     step=0.05)
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        finally:
            if proc.poll() is None:
                proc.kill()
        left = (logs / "jobs_in_flight.txt").read_text().split()
        assert len(left) == 2  # 2 elements for 12 shards
        time.sleep(1.0)  # the elements go on without their orchestrator, recording what they finish
        before = recorded()
        assert before
        resumed = gtl("iteration", "--config", cfg_path, "--run-dir", run_dir)
        assert "iteration 0" in resumed.stdout
        assert check_run(run_dir).size == 24
        after = recorded()
        assert all(after[rel]["sha256"] == e["sha256"] and after[rel]["time"] == e["time"]
                   for rel, e in before.items())  # what the elements recorded was kept, not solved again
        states = squeue_states()
        assert not [j for j in left if states.get(j) in ("RUNNING", "PENDING")]
        assert len(list(logs.glob("*_submission.sh"))) <= 2
        # (the killed orchestrator's claims folder goes with the next submission's clean-up of its leftovers)


def test_pull_mode_a_timed_out_shard_cancels_its_element(tmp_path, tiny_config, slurm, monkeypatch):
    """execution.shard_timeout_s in pull mode: shard 1 sleeps past it; the element solving it is
    cancelled (nothing else would stop it), the other shards land, shard 1 is reported as timed out."""
    from orchestrator.dispatch import DispatchError

    cfg_path, _ = _config(tiny_config, n_tasks=12, shard_size=3, execution={"executor": "serial"})
    ctx, out, jobs = shard_jobs(tmp_path / "run", cfg_path, 12, 3)
    out.folder.mkdir(parents=True, exist_ok=True)  # where the workers stamp a shard's start (solve_stage makes it)
    logs = tmp_path / "logs"
    monkeypatch.setenv("GTL_TEST_SLOW_SHARDS", "shard_00001.parquet")
    monkeypatch.chdir(ROOT)
    backend = make_backend(ExecutionConfig(executor="slurm", workers=2,
                                           options={"time": 5, "poll_s": 0.5, "folder": str(logs), "pull": True}))
    landed = []
    from tests.cluster_fixtures import slow_first_attempt

    with logs_on_failure(logs, *slurm):
        with pytest.raises(DispatchError, match=r"1 of 4 shards failed") as err:
            dispatch_shards(backend, jobs, ctx.cfg.problem, lambda j, r: landed.append(j.index),
                            show_progress=False, worker_fn=slow_first_attempt, shard_timeout_s=8)
        assert "shard 00001: timed out" in str(err.value)
        assert sorted(landed) == [0, 2, 3]
        marker = out.path(1).with_name(f".{out.path(1).name}.attempted")
        element = marker.read_text().strip()
        wait_for(lambda: squeue_states().get(element) not in ("RUNNING", "PENDING", "COMPLETING"), 30,
                 f"element {element} to be cancelled")
        assert squeue_states().get(element, "CANCELLED") == "CANCELLED"
