"""Executor backends with real processes: Dask (LocalCluster), Slurm via submitit's local executor, the
local pool's orphans, shard timeouts, the sbatch scripts (golden files), option errors, the shared
compile cache. Whole runs on a real Dask scheduler and a real Slurm: tests/test_real_dask.py,
tests/test_real_slurm.py."""
from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from io import StringIO
from pathlib import Path

import numpy as np
import pytest
import yaml

from gtl_pipeline.checks import ConfigError
from gtl_pipeline.config import ExecutionConfig, build_dataclass
from orchestrator.dispatch import DispatchError, Progress, ShardJob, dispatch_shards
from orchestrator.executors import check_execution, make_backend
from storage import RunDir
from tests.cluster_fixtures import check_run
from workers.solve_shard import ShardReport

pytestmark = pytest.mark.slow

GOLDEN = Path(__file__).parent / "golden"


def _gtl(*args, check=True, env=None, timeout=240):
    proc = subprocess.run([sys.executable, "-m", "orchestrator.cli", *map(str, args)], capture_output=True,
                          text=True, env=env, timeout=timeout)
    if check:
        assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def _check_run(run_dir: Path, k: int = 0) -> None:
    """The integration check every backend must pass: every task id exactly once, manifest consistent."""
    check_run(run_dir, k)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------------------- whole runs
# `gtl run` on a Dask scheduler and on Slurm arrays, and a killed Dask worker: tests/test_real_dask.py and
# tests/test_real_slurm.py (real `dask scheduler`/`dask worker` processes, a real single-node Slurm).


# ------------------------------------------------------------------------------- dispatch
def fake_worker(task_shard, output, problem_config, warm_from_targets):
    """A stand-in for solve_shard (importable by spawned workers): shard 1 hangs when asked to."""
    if "shard_00001" in str(task_shard) and problem_config.get("hang"):
        time.sleep(300)
    if "shard_00001" in str(task_shard) and problem_config.get("fail"):
        raise ValueError("shard 1 is broken")
    return ShardReport(str(task_shard), str(output), 3, {"solved": 3}, 0.0, 0.0, 0.0)


def _fake_jobs(tmp_path, n=3):
    return [ShardJob(i, str(tmp_path / f"shard_{i:05d}.parquet"), str(tmp_path / f"out_{i:05d}.parquet"), 3)
            for i in range(n)]


def _children(pid: int) -> set[int]:
    """Live (non-zombie) descendants of pid, from /proc."""
    parent_of = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            fields = stat.rsplit(")", 1)[1].split()
            if fields[0] != "Z":
                parent_of[int(d.name)] = int(fields[1])
    found, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, pp in parent_of.items() if pp in frontier} - found
        found |= frontier
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.parametrize("executor", ["local", "dask"])
def test_a_hung_shard_times_out_and_the_others_land(tmp_path, executor):
    backend = make_backend(ExecutionConfig(executor=executor, workers=2))
    landed = []
    t0 = time.perf_counter()
    with pytest.raises(DispatchError) as err:
        dispatch_shards(backend, _fake_jobs(tmp_path, 4), {"hang": True}, lambda job, rep: landed.append(job.index),
                        show_progress=False, shard_timeout_s=3, worker_fn=fake_worker)
    assert time.perf_counter() - t0 < 60
    assert sorted(landed) == [0, 2, 3]
    msg = str(err.value)
    assert "1 of 4 shards failed" in msg and "shard 00001: timed out" in msg and "shard_timeout_s" in msg
    deadline = time.time() + 10
    while _children(os.getpid()) - _resource_trackers() and time.time() < deadline:
        time.sleep(0.1)
    assert not _children(os.getpid()) - _resource_trackers()  # the stuck worker was stopped


def _resource_trackers() -> set[int]:
    out = set()
    for pid in _children(os.getpid()):
        try:
            if b"resource_tracker" in Path(f"/proc/{pid}/cmdline").read_bytes():
                out.add(pid)
        except OSError:
            pass
    return out


def test_a_failing_slurm_job_is_reported_with_its_error_and_log(tmp_path):
    options = {"cluster": "local", "poll_s": 0.1, "folder": str(tmp_path / "logs")}
    backend = make_backend(ExecutionConfig(executor="slurm", workers=2, options=options))
    landed = []
    with pytest.raises(DispatchError) as err:
        dispatch_shards(backend, _fake_jobs(tmp_path, 3), {"fail": True},
                        lambda job, rep: landed.append(job.index), show_progress=False, worker_fn=fake_worker)
    assert sorted(landed) == [0, 2]
    line = next(ln for ln in str(err.value).splitlines() if "shard 00001" in ln)
    assert "ShardJobFailed" in line and "ValueError: shard 1 is broken" in line and str(tmp_path / "logs") in line


def test_progress_is_plain_lines_off_a_terminal(tmp_path, capsys):
    stream = StringIO()
    p = Progress(12, "iter 0 solve", True, interval_s=0.0, stream=stream)
    p.update(6, {"solved": 5, "failed": 1})
    p.close()
    lines = stream.getvalue().splitlines()
    assert lines and re.fullmatch(r"iter 0 solve: 6/12 tasks \(solved 5, acceptable 0, failed 1\), [\d.]+ s", lines[0])
    assert "\r" not in stream.getvalue()
    # through the dispatcher (capsys' stderr is no terminal either)
    dispatch_shards(make_backend(ExecutionConfig(executor="serial")), _fake_jobs(tmp_path), {}, lambda j, r: None,
                    desc="iter 3 solve", worker_fn=fake_worker)
    err = capsys.readouterr().err
    assert "iter 3 solve: 9/9 tasks (solved 9, acceptable 0, failed 0)" in err and "\r" not in err


ORPHAN_SCRIPT = """
import sys
from orchestrator.iteration import run_iteration
if __name__ == "__main__":
    run_iteration(sys.argv[1], sys.argv[2], show_progress=False)
"""


@pytest.mark.parametrize("executor", ["local", "dask"])
def test_workers_exit_when_the_orchestrator_is_killed(tmp_path, tiny_config, executor):
    cfg_path, _ = tiny_config(gtl={"n_tasks": 400, "shard_size": 20}, problem={"intervals": 50},
                              execution={"executor": executor})
    script = tmp_path / "orchestrate.py"
    script.write_text(ORPHAN_SCRIPT)
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path / "run"), str(cfg_path)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        workers: set[int] = set()
        deadline = time.time() + 90
        while time.time() < deadline:
            workers = {p for p in _children(proc.pid)
                       if b"spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes()} if _alive(proc.pid) else set()
            if len(workers) >= 2 and list((tmp_path / "run").glob("iter_000/trajectories/shard_*.parquet")):
                break
            time.sleep(0.1)
        assert len(workers) >= 2, "the pool never started"
        os.kill(proc.pid, signal.SIGKILL)  # mid-solve: no clean-up runs in the orchestrator
        proc.wait(10)
        deadline = time.time() + 5
        while time.time() < deadline and any(_alive(p) for p in workers):
            time.sleep(0.05)
        assert not [p for p in workers if _alive(p)], "worker processes outlived the orchestrator"
    finally:
        if proc.poll() is None:
            proc.kill()


# ------------------------------------------------------------------------------- option errors
@pytest.mark.parametrize("execution, field", [
    ({"executor": "dask", "options": {"bogus": 1}}, "execution.options.bogus"),
    ({"executor": "dask", "options": {"run_dir": "/x"}}, "execution.options.run_dir"),
    ({"executor": "dask", "options": {"jobqueue": {"kind": "kubernetes"}}}, "execution.options.jobqueue.kind"),
    ({"executor": "dask", "options": {"jobqueue": {"kind": "slurm", "cpus": 4}}}, "execution.options.jobqueue.cpus"),
    ({"executor": "dask", "options": {"adapt": {"minimum": 4, "maximum": 2}}}, "execution.options.adapt"),
    ({"executor": "dask", "options": {"scheduler": "tcp://127.0.0.1:1", "jobqueue": {"kind": "slurm"}}},
     "execution.options.jobqueue"),
    ({"executor": "slurm", "options": {"cluster": "local", "time": 0}}, "execution.options.time"),
    ({"executor": "slurm", "options": {"cluster": "local", "setup": "source x"}}, "execution.options.setup"),
    ({"executor": "slurm", "options": {"cluster": "pbs"}}, "execution.options.cluster"),
    ({"executor": "local", "shard_timeout_s": -1}, "execution.shard_timeout_s"),
])
def test_bad_execution_options_name_the_field(execution, field):
    with pytest.raises(ConfigError) as err:
        check_execution(build_dataclass(ExecutionConfig, execution, "execution"))
    assert str(err.value).startswith(field + ":") and "\n" not in str(err.value)


def test_cli_execution_errors_are_one_line_and_write_nothing(tmp_path, tiny_config):
    cfg_path, _ = tiny_config()
    run_dir = tmp_path / "run"
    port = _free_port()  # nothing listens there
    cases = [(["--scheduler", f"tcp://127.0.0.1:{port}"], "execution.options.scheduler: no Dask scheduler reachable"),
             (["--executor", "nonesuch"], "execution.executor: unknown executor 'nonesuch'"),
             (["--executor", "local", "--scheduler", "tcp://127.0.0.1:1"], "--scheduler:")]
    if not __import__("shutil").which("sbatch"):
        cases.append((["--executor", "slurm"], "execution.options.cluster: no Slurm on this machine"))
    for flags, message in cases:
        proc = _gtl("run", "--config", cfg_path, "--run-dir", run_dir, *flags, check=False)
        assert proc.returncode == 2 and message in proc.stderr, (flags, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
        assert not run_dir.exists()


def test_solve_time_limit_records_the_status_and_leaves_it_out_of_training(tmp_path):
    from gtl_pipeline.problems.registry import make_problem
    from orchestrator.train import fit_targets
    from tests.conftest import TINY_SWINGUP

    with pytest.raises(ConfigError, match=r"^problem.solve_time_limit_s:"):
        make_problem({**TINY_SWINGUP["problem"], "solve_time_limit_s": -1})
    problem = make_problem({**TINY_SWINGUP["problem"], "solve_time_limit_s": 1e-6})
    res = problem.build().solve(problem.task_space.sample(1, 0)[0])
    assert res.status == "Maximum_WallTime_Exceeded" and res.outcome == "failed"

    from orchestrator.sampling import sample_tasks
    from orchestrator.run import open_run
    from orchestrator.solve import solve_stage
    from orchestrator.tasks import TaskSet, write_tasks

    cfg = {**TINY_SWINGUP, "problem": {**TINY_SWINGUP["problem"], "solve_time_limit_s": 1e-6},
           "execution": {"executor": "serial"}}
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(cfg))
    ctx = open_run(tmp_path / "run", path, show_progress=False)
    shards = write_tasks(ctx, ctx.rd.shards_of(0, "tasks"), TaskSet(*sample_tasks(ctx.problem.task_space, 4, 0, 0)), 0)
    solve_stage(ctx, 0, shards)
    batch = ctx.rd.shards_of(0, "trajectories").read_trajectories()
    assert set(batch.status) == {"Maximum_WallTime_Exceeded"} and set(batch.outcome) == {"failed"}
    tau, _, _, n_failed = fit_targets([batch])
    assert len(tau) == 0 and n_failed == 4


def test_execution_section_is_not_part_of_the_run(tmp_path, tiny_config):
    from orchestrator.run import open_run
    from storage import RunDirError

    cfg_path, cfg = tiny_config()
    ctx = open_run(tmp_path / "run", cfg_path, show_progress=False)
    other, _ = tiny_config(execution={"executor": "dask", "workers": 3, "shard_timeout_s": 60,
                                      "options": {"memory_limit": "2GB"}})
    ctx2 = open_run(tmp_path / "run", other, show_progress=False)
    assert (ctx2.cfg.execution.executor, ctx2.cfg.execution.workers) == ("dask", 3)
    assert ctx.rd.config()["execution"] == cfg["execution"]  # the snapshot is unchanged
    ctx3 = open_run(tmp_path / "run", show_progress=False, execution={"executor": "serial"})
    assert ctx3.cfg.execution.executor == "serial" and ctx3.cfg.execution.options == {}
    meaning, _ = tiny_config(gtl={"n_tasks": 13})
    with pytest.raises(RunDirError, match="gtl"):
        open_run(tmp_path / "run", meaning, show_progress=False)


# ------------------------------------------------------------------------------- sbatch scripts
def _normalised(text: str, run_dir: Path) -> str:
    return text.replace(str(run_dir), "<RUN_DIR>").replace(sys.executable, "<PYTHON>")


def _golden(name: str, text: str) -> None:
    path = GOLDEN / name
    if os.environ.get("GTL_UPDATE_GOLDEN"):
        path.write_text(text)
    assert text == path.read_text(), f"{name} changed (GTL_UPDATE_GOLDEN=1 rewrites tests/golden/)"


SLURM_OPTIONS = {"partition": "cpu", "time": 30, "mem": "4G", "account": "gtl", "array_parallelism": 64,
                 "setup": ["source /opt/venv/bin/activate"], "additional": {"constraint": "avx2"}}


def test_submitit_sbatch_script_golden():
    from orchestrator.executors.slurm import sbatch_script

    run_dir = Path("/scratch/runs/walk")
    text = sbatch_script({**SLURM_OPTIONS, "run_dir": run_dir}, 12)
    _golden("submitit_array.sbatch", _normalised(text, run_dir))


def test_dask_jobqueue_job_script():
    from orchestrator.executors.dask import check_options, jobqueue_cluster

    options = {"jobqueue": {"kind": "slurm", "cores": 4, "memory": "8GB", "queue": "cpu", "walltime": "01:00:00",
                            "job_script_prologue": ["source /opt/venv/bin/activate"],
                            "scheduler_options": {"host": "127.0.0.1"}}}
    check_options(options)
    cluster = jobqueue_cluster(options)
    try:
        script = cluster.job_script()
    finally:
        cluster.close()
    for line in ("#SBATCH -p cpu", "#SBATCH --cpus-per-task=4", "#SBATCH -t 01:00:00", "export OMP_NUM_THREADS=1",
                 "source /opt/venv/bin/activate", "--nthreads 1", "--nworkers 4"):
        assert line in script, (line, script)


def test_gtl_submit_prints_an_array_script_that_solves_and_records(tmp_path, tiny_config):
    from orchestrator.run import open_run
    from orchestrator.solve import solve_stage

    options = {**SLURM_OPTIONS, "cluster": "local", "setup": ['echo "array element $SLURM_ARRAY_TASK_ID" >&2']}
    cfg_path, _ = tiny_config(execution={"executor": "slurm", "options": options})
    run_dir = tmp_path / "run"
    open_run(run_dir, cfg_path, show_progress=False)
    # a run directory's stored setup lines are never printed into a script to run: they come from --config
    refused = _gtl("submit", "--print-script", "--run-dir", run_dir, "--time", 20, check=False)
    assert refused.returncode == 2 and "execution.options.setup" in refused.stderr
    script = _gtl("submit", "--print-script", "--run-dir", run_dir, "--time", 20, "--config", cfg_path).stdout
    _golden("array_script.sbatch", _normalised(script, run_dir.absolute()))
    assert (run_dir / "slurm_logs").is_dir()
    # what Slurm would do: run the script once per array element (the #SBATCH lines are comments to bash)
    path = tmp_path / "array.sbatch"
    path.write_text(script)
    for i in range(2):
        proc = subprocess.run(["bash", str(path)], env={**os.environ, "SLURM_ARRAY_TASK_ID": str(i)},
                              capture_output=True, text=True, timeout=240)
        assert proc.returncode == 0, proc.stderr[-3000:]
        assert json.loads(proc.stdout)["rows"] == 6
    _check_run(run_dir)
    # the orchestrator finds them solved (nothing is dispatched again) and goes on from there
    ctx = open_run(run_dir, show_progress=False)
    from orchestrator.tasks import task_shards_for

    assert solve_stage(ctx, 0, task_shards_for(ctx, 0)) == []
    proc = _gtl("submit", "--print-script", "--run-dir", run_dir, check=False)
    assert proc.returncode == 2 and "nothing to submit" in proc.stderr


def test_record_shards_is_one_manifest_update(tmp_path, monkeypatch):
    rd = RunDir(tmp_path / "run")
    rd.create({"a": 1}, "a: 1\n")
    folder = rd.trajectories_dir(0)
    folder.mkdir(parents=True)
    items = []
    for i in range(3):
        (folder / f"shard_{i:05d}.parquet").write_bytes(bytes([i]) * 10)
        items.append((0, "trajectories", folder / f"shard_{i:05d}.parquet", 5, {"counts": {"solved": 5}}))
    saves = []
    save = rd._save
    monkeypatch.setattr(rd, "_save", lambda m: (saves.append(1), save(m)))
    entries = rd.record_shards(items)
    assert len(saves) == 1 and [e["rows"] for e in entries] == [5, 5, 5]
    assert rd.record_shards(items) == entries and len(saves) == 1  # unchanged: no write
    assert rd.record_shard(*items[0]) == entries[0]
    assert set(rd.shards(0, "trajectories")) == {f"iter_000/trajectories/shard_{i:05d}.parquet" for i in range(3)}


def test_manifest_snapshot_reads_once_and_sees_own_updates(tmp_path, monkeypatch):
    rd = RunDir(tmp_path / "run")
    rd.create({"a": 1}, "a: 1\n")
    out = rd.shards_of(0, "trajectories")
    out.folder.mkdir(parents=True)
    for i in range(3):
        out.path(i).write_bytes(bytes([i]) * 10)
    out.record(out.path(0), 5)
    loads = []
    load = rd.load
    monkeypatch.setattr(rd, "load", lambda: (loads.append(1), load())[1])
    with rd.snapshot():
        assert [out.is_complete(i) for i in range(3)] == [True, False, False]
        assert len(loads) == 1
        out.record(out.path(1), 5)  # this process's own update is seen inside
        assert out.is_complete(1) and len(out.recorded()) == 2
    assert out.is_complete(1) and len(loads) > 2  # outside: read from the file again


# ------------------------------------------------------------------------------- shared compile cache
COMPILE_SCRIPT = """
import sys
import casadi as ca
from gtl_pipeline.problems.blocks import compile_functions
x = ca.SX.sym("x", 3)
f = ca.Function("cache_probe", [x], [ca.sumsqr(x) + ca.sin(x[0])])
paths = compile_functions([[f]], cache_dir=sys.argv[1], flags=("-O0",), compiler=sys.argv[2])
g = ca.external("cache_probe", str(paths["cache_probe"]))
print(float(g([1.0, 2.0, 3.0])))
"""


def test_two_workers_sharing_the_compile_cache_compile_once(tmp_path):
    """Two processes start the same compile at once: one runs the compiler, the other waits for its
    lock and loads the library; both evaluate it correctly."""
    cache, count = tmp_path / "cache", tmp_path / "compiles"
    cc = tmp_path / "cc"  # the real gcc, slowed down and counted
    cc.write_text(f'#!/bin/sh\necho $$ >> {count}\nsleep 1\nexec gcc "$@"\n')
    cc.chmod(0o755)
    script = tmp_path / "compile.py"
    script.write_text(COMPILE_SCRIPT)
    procs = [subprocess.Popen([sys.executable, str(script), str(cache), str(cc)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, cwd=Path(__file__).parent.parent) for _ in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-2000:] for o in outs]
    expected = 1 + 4 + 9 + np.sin(1.0)
    assert [float(o[0]) for o in outs] == pytest.approx([expected, expected])
    assert len(count.read_text().split()) == 1  # compiled once
    assert [p.name for p in cache.iterdir() if p.suffix == ".so"] and not list(cache.glob(".gen-*"))


def test_slurm_pull_option_is_checked():
    from orchestrator.executors.slurm import check_options

    with pytest.raises(ConfigError, match=r"^execution.options.pull: must be true or false"):
        check_options({"pull": "yes"})
    with pytest.raises(ConfigError, match=r"^execution.options.pull: needs cluster: slurm"):
        check_options({"pull": True, "cluster": "local"})


def _pull_stand_in(output):
    if output.endswith("bad"):
        raise ValueError("this shard's function raised")
    return {"output": output, "rows": 1}


def test_a_pull_element_skips_claimed_and_finished_shards_and_retakes_its_own(tmp_path, monkeypatch):
    """What one pull element does (no Slurm needed): shard 1 is claimed by another element (skipped),
    shard 2 by this element before a requeue (retaken), shard 3 raises (reported, the element goes
    on); a second pass (a requeue after all) finds every report written and solves nothing again."""
    from orchestrator.executors.slurm import PullCall

    folder = tmp_path / "claims"
    folder.mkdir()
    calls = [((str(tmp_path / name),), {}) for name in ("a", "b", "c", "bad", "e")]
    (folder / "1.claim").write_text("77_1\n")
    (folder / "2.claim").write_text("77_0\n")
    monkeypatch.setenv("SLURM_ARRAY_JOB_ID", "77")
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "0")
    done = PullCall(_pull_stand_in, calls, str(folder))()
    assert [d["index"] for d in done] == [0, 2, 3, 4]
    assert "this shard's function raised" in done[2]["error"] and done[3]["report"]["output"].endswith("e")
    assert (folder / "0.claim").read_text() == "77_0\n" and not (folder / "1.done").exists()
    assert json.loads((folder / "4.done").read_text())["element"] == "77_0"
    assert PullCall(_pull_stand_in, calls, str(folder))() == []
