"""End to end on the swing-up problem, every layer real: process pool, Ipopt, Parquet/MCAP, torch."""
import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor

import duckdb
import numpy as np
import pytest

from gtl_pipeline.config import ExecutionConfig
from orchestrator.dispatch import dispatch_shards
from orchestrator.executors import make_backend
from orchestrator.iteration import run_iteration
from orchestrator.sampling import sample_tasks
from orchestrator.run import open_run
from orchestrator.solve import solve_stage
from orchestrator.tasks import TaskSet, write_tasks
from orchestrator.train import train_stage
from storage import RunDir, read_mcap_joint_states, read_task_shard, read_trajectory_shard, summarize
from workers.solve_shard import solve_shard

pytestmark = pytest.mark.slow


def _gtl(*args, check=True):
    proc = subprocess.run([sys.executable, "-m", "orchestrator.cli", *map(str, args)], capture_output=True, text=True)
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def test_two_iterations_of_gtl0(tmp_path, tiny_config):
    cfg_path, cfg = tiny_config()
    run_dir = tmp_path / "run"
    s0 = run_iteration(run_dir, cfg_path, show_progress=False)
    s1 = run_iteration(run_dir, show_progress=False)
    assert (s0["iteration"], s0["label"], s1["iteration"], s1["label"]) == (0, "regression", 1, "gtl0_iter1")
    rd = RunDir(run_dir)
    assert rd.completed_iterations() == [0, 1]
    n = cfg["gtl"]["n_tasks"]
    # iteration 1 solved the tasks iteration 0 published, guided and warm-started from Z
    _, targets = read_task_shard(rd.targets_dir(0) / "shard_00000.parquet")
    meta1, traj1 = read_trajectory_shard(rd.trajectories_dir(1) / "shard_00000.parquet")
    np.testing.assert_array_equal(traj1.task_id, targets.task_id)
    np.testing.assert_allclose(traj1.Z_X, targets.Z_X)
    assert meta1.rho == cfg["gtl"]["rho"] and set(traj1.start) <= {"warm", "cold_fallback"}
    assert np.all(np.isfinite(traj1.guide_distance[traj1.outcome != "failed"]))
    assert s1["guidance"]["median_rho_D_over_J"] > 0
    # fresh tasks every iteration (GTL-0)
    _, traj0 = read_trajectory_shard(rd.trajectories_dir(0) / "shard_00000.parquet")
    assert not np.intersect1d(traj0.task_id, traj1.task_id).size
    assert not np.allclose(traj0.tau, traj1.tau[: len(traj0.tau)])
    for k in (0, 1):
        assert rd.checkpoint_path(k).exists() and (rd.targets_dir(k) / "shard_00000.parquet").exists()
        mc = read_mcap_joint_states(rd.trajectories_dir(k) / "shard_00000.mcap")
        assert len(mc) == n // 2
    # the dataset is queryable by other tools
    rows = duckdb.sql(f"select count(*), count(distinct iteration) from "
                      f"'{run_dir}/iter_*/trajectories/*.parquet'").fetchall()[0]
    assert rows == (2 * n, 2)
    summary = summarize(run_dir)
    assert summary["checksums"]["mismatched"] == [] and summary["checksums"]["unrecorded"] == []
    # the warm start was used: training of iteration 1 started from W^0, on iteration 1's solutions only
    training = json.loads(rd.training_path(1).read_text())
    assert training["warm_start"] is True and training["trained_on_iterations"] == [1]
    assert training["n_train"] + training["n_val"] == n

    # held-out evaluation: every iteration, the data-size control, paired bootstrap comparisons
    ev = json.loads(_gtl("evaluate", "--run-dir", run_dir, "--json").stdout)
    models = {r["model"] for r in ev["rows"]}
    baselines = set(ev["baselines"])  # kNN, polynomial ridge, ridge per side of the swing-up's initial angle
    assert [b.split("_")[1][:4] for b in ev["baselines"]] == ["knn", "poly", "poly"]
    assert models == {"regression", "gtl0_iter1", f"regression_control_{2 * n}tasks"} | baselines
    assert all(r["vs"] == "original" for r in ev["rows"] if r["model"] in baselines)  # no guided solves
    assert {r["vs"] for r in ev["rows"]} == {"original", "guided"}
    assert set(ev["prediction_feasibility"]) == models  # every prediction re-checked for feasibility
    for r in ev["rows"]:
        assert r["n"] == cfg["evaluation"]["n_tasks"] and 0 <= r["frac_above_0.01"] <= 1 and r["mean"] > 0
    assert {(c["a"], c["errors"]) for c in ev["comparisons"]} == {("gtl0_iter1", "vs_original"),
                                                                  ("gtl0_iter1", "vs_guided")}
    assert {c["b"] for c in ev["comparisons"] if c["errors"] == "vs_guided"}.isdisjoint(baselines)
    assert all(c["low"] <= c["diff"] <= c["high"] for c in ev["comparisons"])
    # a second evaluation reuses every solve (nothing new lands in the manifest)
    before = len(rd.shards())
    _gtl("evaluate", "--run-dir", run_dir, "--json")
    assert len(rd.shards()) == before

    fig = run_dir / "eval.png"
    _gtl("plot", "--run-dir", run_dir, "--out", fig)
    assert fig.stat().st_size > 10_000
    val = json.loads(_gtl("validate", rd.trajectories_dir(0), "--json").stdout)
    assert val["n"] == n and val["pass_fraction"] == 1.0
    tau_args = []
    for name, v in zip(meta1.param_names, traj1.tau[0]):
        tau_args += ["--tau", f"{name}={v}"]
    pred = json.loads(_gtl("predict", "--checkpoint", rd.checkpoint_path(1), *tau_args, "--json").stdout)
    assert np.asarray(pred["X"]).shape == (cfg["problem"]["L_T"], 4)
    from gtl_pipeline.training import load_checkpoint

    X_ref, T_ref = load_checkpoint(rd.checkpoint_path(1))[0].predict(traj1.tau[:1])
    np.testing.assert_allclose(pred["X"], X_ref[0], rtol=1e-6, atol=1e-9)
    assert pred["T"] == pytest.approx(T_ref[0])

    # retraining: W^0's targets were solved by iteration 1, so W^0 is frozen; W^1 may be retrained
    assert _gtl("train", "--run-dir", run_dir, "--iteration", 0, check=False).returncode == 2
    _gtl("train", "--run-dir", run_dir, "--iteration", 1)
    assert list(rd.iteration_dir(1).glob("targets.stale-*")) and (rd.targets_dir(1) / "shard_00000.parquet").exists()

    # train_window = 0: W^1 refitted on every iteration's solutions
    from orchestrator.methods import get_method

    ctx = open_run(run_dir, show_progress=False)
    wide = dataclasses.replace(ctx.cfg, gtl=dataclasses.replace(ctx.cfg.gtl, train_window=0))
    summary = train_stage(ctx, 1, get_method(wide).training_iterations(1))
    assert summary["trained_on_iterations"] == [0, 1] and summary["n_train"] + summary["n_val"] == 2 * n


def test_rerun_does_not_recompute_and_corrupt_shard_is_recomputed(tmp_path, tiny_config):
    cfg_path, _ = tiny_config()
    ctx = open_run(tmp_path / "run", cfg_path, show_progress=False)
    rd = ctx.rd
    tasks = TaskSet(*sample_tasks(ctx.problem.task_space, 12, 0, 0))
    shards = write_tasks(ctx, rd.shards_of(0, "tasks"), tasks, 0)
    assert len(solve_stage(ctx, 0, shards)) == 2
    out = rd.trajectories_dir(0) / "shard_00001.parquet"
    before = out.stat().st_mtime_ns
    assert solve_stage(ctx, 0, shards) == []  # nothing to do
    assert out.stat().st_mtime_ns == before
    out.write_bytes(out.read_bytes()[:100])  # corrupt it
    reports = solve_stage(ctx, 0, shards)
    assert [r["output"] for r in reports] == [str(out)]
    assert read_trajectory_shard(out)[1].task_id.size == 6
    assert list(out.parent.glob("shard_00001.parquet.stale-*"))  # the bad file was kept aside, not lost


def test_killed_worker_is_retried_and_nothing_is_lost(tmp_path, tiny_config):
    n, size = 48, 4
    cfg_path, _ = tiny_config(gtl={"n_tasks": n, "shard_size": size}, problem={"intervals": 50})
    ctx = open_run(tmp_path / "run", cfg_path, show_progress=False)
    rd, cfg = ctx.rd, ctx.cfg
    shards = write_tasks(ctx, rd.shards_of(0, "tasks"), TaskSet(*sample_tasks(ctx.problem.task_space, n, 0, 0)), 0)
    from orchestrator.dispatch import ShardJob

    out = rd.shards_of(0, "trajectories")
    jobs = [ShardJob(i, str(s), str(out.path(i)), size) for i, s in enumerate(shards)]
    pools, killed = [], []
    backend = make_backend(ExecutionConfig(executor="local", workers=2))
    create = backend.create

    def factory():
        pools.append(create())
        return pools[-1]

    backend.create = factory

    def killer():
        # as soon as the first shard has landed the workers are warm and the rest are in flight
        deadline = time.time() + 120
        while not rd.shards(0, "trajectories") and time.time() < deadline:
            time.sleep(0.01)
        pid = next(iter(pools[0]._processes))
        os.kill(pid, signal.SIGKILL)
        killed.append(pid)

    threading.Thread(target=killer, daemon=True).start()
    reports = dispatch_shards(backend, jobs, cfg.problem, lambda job, rep: out.record(rep["output"], rep["rows"]),
                              show_progress=False)
    assert killed and len(pools) == 2  # the broken pool was replaced once
    assert len(reports) == len(jobs)
    assert len(rd.shards(0, "trajectories")) == len(jobs)
    total = sum(read_trajectory_shard(rd.trajectories_dir(0) / s.name)[1].task_id.size for s in shards)
    assert total == n


def test_cli_solve_inspect_worker(tmp_path, tiny_config):
    cfg_path, _ = tiny_config()
    out = tmp_path / "solve"
    res = json.loads(_gtl("solve", "--config", cfg_path, "--tasks", 8, "--out", out, "--json").stdout)
    assert res["rows"] == 8 and sum(res["outcome"].values()) == 8
    ins = json.loads(_gtl("inspect", out / "iter_000/trajectories/shard_00000.parquet", "--json").stdout)
    assert ins["rows"] == 6 and "X" in json.dumps(ins["schema"])
    # a cluster job: one shard in, one shard out; a second run reuses the output
    shard = out / "iter_000/tasks/shard_00001.parquet"
    dest = tmp_path / "job_out.parquet"
    r1 = json.loads(_gtl("worker", "solve-shard", shard, "--out", dest).stdout)
    r2 = json.loads(_gtl("worker", "solve-shard", shard, "--out", dest).stdout)
    assert r1["rows"] == 2 and not r1["reused"] and r2["reused"]
    assert dest.with_suffix(".mcap").exists()
    bad = tmp_path / "bad.parquet"
    bad.write_bytes(b"not a parquet file")
    proc = _gtl("inspect", bad, check=False)
    assert proc.returncode == 2 and "bad.parquet" in proc.stderr


def test_walking_shards_through_the_cli(tmp_path):
    """The walking problem through the same worker / storage / validation path (reduced size)."""
    import yaml

    cfg = yaml.safe_load(open("configs/talos_walk.yaml"))
    cfg["problem"].update(knots=8, L_T=50)
    cfg["gtl"].update(n_tasks=2, shard_size=2)
    cfg["network"].update(n_up=3, hidden_size=16)
    cfg["execution"] = {"executor": "serial"}
    path = tmp_path / "walk.yaml"
    path.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "walk"
    res = json.loads(_gtl("solve", "--config", path, "--tasks", 2, "--out", out, "--json").stdout)
    assert res["rows"] == 2 and res["outcome"].get("solved", 0) + res["outcome"].get("acceptable", 0) == 2
    meta, batch = read_trajectory_shard(out / "iter_000/trajectories/shard_00000.parquet")
    assert meta.state_names[0] == "leg_left_1_joint" and batch.X.shape == (2, 50, 24)
    assert {k: v.shape for k, v in batch.extras.items()} == {"base_q": (2, 50, 7), "base_v": (2, 50, 6),
                                                            "stance_wrench": (2, 50, 6), "cost_terms": (2, 50, 6)}
    mc = read_mcap_joint_states(out / "iter_000/trajectories/shard_00000.mcap")
    first = next(iter(mc.values()))
    assert first["position"].shape == (50, 12) and first["effort"].shape == (50, 12)  # 12 torques = efforts
    val = json.loads(_gtl("validate", out, "--json").stdout)
    checks = set(val["shards"][0]["trajectories"][0]["violations"])
    assert {"landing_position", "periodicity", "cop", "friction", "torque_limit"} <= checks


def test_walking_cost_split_is_stored_as_shard_columns_and_inspected(tmp_path):
    """The per-trajectory cost terms are plain Parquet columns (scalar_cost_*) that add up to the cost,
    and `gtl inspect` prints their share of it."""
    import yaml

    cfg = yaml.safe_load(open("configs/talos_walk.yaml"))
    cfg["problem"].update(knots=8, L_T=50, interior_wrench=True)
    cfg["execution"] = {"executor": "serial"}
    path = tmp_path / "walk.yaml"
    path.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "walk"
    _gtl("solve", "--config", path, "--tasks", 2, "--out", out, "--json")
    shard = out / "iter_000/trajectories/shard_00000.parquet"
    meta, batch = read_trajectory_shard(shard)
    cost_names = [n for n in meta.scalar_names if n.startswith("cost_")]
    # the cost split, and the multi-start spread of the walking config (problem.multistart: ms_*)
    assert cost_names and all(n.startswith(("cost_", "ms_")) for n in meta.scalar_names)
    assert np.all(batch.scalars["ms_starts"] == cfg["problem"]["multistart"]["k"])
    ok = batch.converged
    np.testing.assert_allclose(batch.scalars["cost_total"][ok], batch.cost[ok], rtol=1e-9)
    parts = sum(batch.scalars[n] for n in cost_names if n != "cost_total")
    np.testing.assert_allclose(parts[ok], batch.cost[ok], rtol=1e-9)
    cols = duckdb.sql(f"select scalar_cost_effort, cost from '{shard}'").fetchall()
    assert len(cols) == 2
    text = _gtl("inspect", shard).stdout
    assert "cost_effort" in text and "% of the cost" in text
