"""storage/: batches, Parquet shards, run directory, inspect (real files in tmp_path, no mocks)."""
from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import stat

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

from storage import (
    OverwriteError,
    RunDir,
    RunDirError,
    ShardError,
    ShardMeta,
    TaskBatch,
    TrajectoryBatch,
    atomic_path,
    atomic_write_bytes,
    format_summary,
    read_task_shard,
    read_trajectory_shard,
    sha256_file,
    summarize,
    write_task_shard,
    write_trajectory_shard,
)

N, L_T, P, Q = 5, 200, 4, 1


def make_meta(iteration=0, extras=False, **kw) -> ShardMeta:
    return ShardMeta(
        problem="swingup", param_names=["x_goal", "mass"], param_units=["m", "kg"],
        state_names=["x", "theta", "x_dot", "theta_dot"], control_names=["F"], L_T=L_T, iteration=iteration,
        extra_names={"wrench": ["fx", "fz", "tau"]} if extras else {}, **kw)


def make_batch(meta: ShardMeta, n=N, guided=False, seed=0, id0=0) -> TrajectoryBatch:
    rng = np.random.default_rng(seed)
    kw = {}
    if guided:
        kw = dict(Z_X=rng.normal(size=(n, L_T, P)), Z_T=rng.uniform(1, 3, n),
                  lam_X=rng.normal(size=(n, L_T, P)), lam_T=rng.normal(size=n))
    outcomes = np.array(["solved", "acceptable", "failed", "solved", "solved"] * n)[:n]
    return TrajectoryBatch(
        task_id=np.arange(id0, id0 + n), iteration=meta.iteration, tau=rng.uniform(-1, 1, (n, 2)),
        T=rng.uniform(1, 3, n), X=rng.normal(size=(n, L_T, P)), U=rng.normal(size=(n, L_T, Q)),
        status=np.where(outcomes == "failed", "Maximum_Iterations_Exceeded", "Solve_Succeeded"),
        outcome=outcomes, start=np.array(["cold", "warm", "cold_fallback", "warm", "cold"] * n)[:n],
        iterations=rng.integers(5, 500, n), solve_time_s=rng.uniform(0.1, 2, n), wall_time_s=rng.uniform(0.1, 2, n),
        cost=rng.uniform(0, 10, n), guide_distance=rng.uniform(0, 1, n) if guided else np.full(n, np.nan),
        extras={k: rng.normal(size=(n, L_T, len(v))) for k, v in meta.extra_names.items()}, **kw)


def assert_batches_equal(a: TrajectoryBatch, b: TrajectoryBatch) -> None:
    assert a.iteration == b.iteration and len(a) == len(b)
    for name in TrajectoryBatch._SPEC:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            np.testing.assert_array_equal(x, y, err_msg=name)
    assert set(a.extras) == set(b.extras)
    for k in a.extras:
        np.testing.assert_array_equal(a.extras[k], b.extras[k])


# ------------------------------------------------------------------ atomic

def test_atomic_write_and_checksum(tmp_path):
    path = tmp_path / "sub" / "f.bin"
    atomic_write_bytes(path, b"hello")
    assert path.read_bytes() == b"hello"
    assert sha256_file(path) == hashlib.sha256(b"hello").hexdigest()
    assert stat.S_IMODE(path.stat().st_mode) & 0o044, "mkstemp's 0600 must not leak into shards"
    with pytest.raises(RuntimeError):
        with atomic_path(path) as tmp:
            tmp.write_bytes(b"partial")
            raise RuntimeError("crash")
    assert path.read_bytes() == b"hello"
    assert os.listdir(path.parent) == ["f.bin"], "temp file left behind"


def test_atomic_refuses_overwrite_of_different_content(tmp_path):
    path = tmp_path / "f.bin"
    atomic_write_bytes(path, b"a", overwrite=False)
    atomic_write_bytes(path, b"a", overwrite=False)  # identical: accepted
    with pytest.raises(OverwriteError):
        atomic_write_bytes(path, b"b", overwrite=False)
    assert path.read_bytes() == b"a"
    atomic_write_bytes(path, b"b", overwrite=True)
    assert path.read_bytes() == b"b"
    assert os.listdir(tmp_path) == ["f.bin"]


# ------------------------------------------------------------------ batches

def test_from_rows_round_trip_and_row_ops():
    meta = make_meta(extras=True)
    batch = make_batch(meta, guided=True)
    rows = batch.to_rows()
    rows[0]["tau"] = dict(zip(meta.param_names, rows[0]["tau"]))  # tau may come named
    again = TrajectoryBatch.from_rows(meta, rows)
    assert_batches_equal(batch, again)
    sel = again.select(again.outcome == "solved")
    assert len(sel) == 3 and list(sel.task_id) == [0, 3, 4]
    assert sel.extras["wrench"].shape == (3, L_T, 3)
    both = TrajectoryBatch.concat([sel, again.select([1, 2])])
    assert list(both.task_id) == [0, 3, 4, 1, 2]
    np.testing.assert_array_equal(both.Z_X[3], batch.Z_X[1])
    empty = TrajectoryBatch.from_rows(make_meta(), [])
    assert len(empty) == 0 and empty.X.shape == (0, L_T, P)


def test_batch_validation_names_the_field():
    meta = make_meta()
    rows = make_batch(meta).to_rows()
    bad = [dict(r) for r in rows]
    bad[2]["X"] = np.zeros((L_T, P + 1))
    with pytest.raises(ValueError, match=r"row 2: X has shape"):
        TrajectoryBatch.from_rows(meta, bad)
    bad = [dict(r) for r in rows]
    del bad[1]["cost"]
    with pytest.raises(ValueError, match=r"row 1: missing \['cost'\]"):
        TrajectoryBatch.from_rows(meta, bad)
    batch = make_batch(meta)
    batch.U = np.zeros((N, L_T, 2))
    with pytest.raises(ValueError, match=r"TrajectoryBatch\.U"):
        batch.validate(meta)
    with pytest.raises(ValueError, match=r"TrajectoryBatch\.outcome"):
        TrajectoryBatch.from_rows(meta, [dict(rows[0], outcome="great")])
    with pytest.raises(ValueError, match=r"TrajectoryBatch\.extras"):
        make_batch(meta).validate(make_meta(extras=True))
    with pytest.raises(ValueError, match=r"TaskBatch\.Z_X/Z_T"):
        TaskBatch(task_id=[0], iteration=0, tau=[[0.0, 1.0]], Z_X=np.zeros((1, L_T, P)))
    with pytest.raises(ValueError, match=r"TaskBatch\.tau"):
        TaskBatch(task_id=[0], iteration=0, tau=[[0.0, 1.0, 2.0]]).validate(meta)


# ------------------------------------------------------------------ parquet

@pytest.mark.parametrize("guided,extras", [(False, False), (True, True)])
def test_trajectory_shard_round_trip(tmp_path, guided, extras):
    meta = make_meta(iteration=2, extras=extras, rho=3.0, gamma=0.5)
    batch = make_batch(meta, guided=guided)
    path = tmp_path / "shard_00000.parquet"
    write_trajectory_shard(path, meta, batch, row_group_size=2)
    meta2, batch2 = read_trajectory_shard(path)
    assert meta2 == meta
    assert_batches_equal(batch, batch2)
    pf = pq.ParquetFile(path)
    assert pf.metadata.num_row_groups == 3
    assert pf.metadata.row_group(0).column(0).compression == "ZSTD"
    expected = ["task_id", "iteration", "tau", "tau_x_goal", "tau_mass", "T", "X", "U", "status", "outcome",
                "start", "iterations", "solve_time_s", "wall_time_s", "cost", "guide_distance"]
    expected += ["Z_X", "Z_T", "lam_X", "lam_T"] if guided else []
    expected += ["extra_wrench"] if extras else []
    assert pf.schema_arrow.names == expected
    assert pf.schema_arrow.field("X").type == pa.fixed_shape_tensor(pa.float64(), [L_T, P])
    info = json.loads(pf.schema_arrow.metadata[b"gtl"])
    assert info["kind"] == "trajectories" and (info["p"], info["q"], info["L_T"]) == (P, Q, L_T)
    np.testing.assert_array_equal(pq.read_table(path, columns=["tau_mass"]).column(0).to_numpy(), batch.tau[:, 1])
    empty = batch.select(np.zeros(N, dtype=bool))
    write_trajectory_shard(tmp_path / "empty.parquet", meta, empty)
    assert_batches_equal(read_trajectory_shard(tmp_path / "empty.parquet")[1], empty)


def test_task_shard_round_trip(tmp_path):
    meta = make_meta(iteration=1, rho=2.0, gamma=0.25)
    full = make_batch(meta, guided=True)
    for name, kw in [("plain", {}), ("guided", dict(Z_X=full.Z_X, Z_T=full.Z_T, lam_X=full.lam_X, lam_T=full.lam_T))]:
        tasks = TaskBatch(task_id=full.task_id, iteration=1, tau=full.tau, **kw)
        path = tmp_path / f"{name}.parquet"
        write_task_shard(path, meta, tasks)
        meta2, tasks2 = read_task_shard(path)
        assert (meta2.rho, meta2.gamma) == (2.0, 0.25)
        for field in ("task_id", "tau", "Z_X", "Z_T", "lam_X", "lam_T"):
            a, b = getattr(tasks, field), getattr(tasks2, field)
            assert (a is None) == (b is None)
            if a is not None:
                np.testing.assert_array_equal(a, b)
    both = TaskBatch.concat([tasks2.select([4]), tasks2.select(np.arange(N) < 2)])
    assert list(both.task_id) == [4, 0, 1] and both.Z_X.shape == (3, L_T, P)
    np.testing.assert_array_equal(both.lam_T, full.lam_T[[4, 0, 1]])
    with pytest.raises(ValueError, match="present in some batches only"):
        TaskBatch.concat([tasks2, TaskBatch(full.task_id, 1, full.tau)])
    with pytest.raises(ShardError, match="is a tasks shard, expected trajectories"):
        read_trajectory_shard(tmp_path / "plain.parquet")


def test_shards_open_in_duckdb_and_pyarrow_dataset(tmp_path):
    meta = make_meta()
    batches = [make_batch(meta, seed=s, id0=10 * s) for s in range(3)]
    for s, b in enumerate(batches):
        write_trajectory_shard(tmp_path / f"shard_{s:05d}.parquet", meta, b)
    one = tmp_path / "shard_00000.parquet"
    count, avg_t = duckdb.sql(f"select count(*), avg(T) from '{one}'").fetchall()[0]
    assert count == N and avg_t == pytest.approx(batches[0].T.mean())
    n_solved, = duckdb.sql(f"select count(*) from '{tmp_path}/*.parquet' where outcome = 'solved' and tau_mass > -2").fetchall()[0]
    assert n_solved == 9
    table = ds.dataset(tmp_path, format="parquet").to_table()
    assert table.num_rows == 3 * N
    assert sorted(table.column("task_id").to_pylist()) == sorted(np.concatenate([b.task_id for b in batches]).tolist())
    assert table.schema.field("X").type == pa.fixed_shape_tensor(pa.float64(), [L_T, P])


def test_corrupt_shards_raise_shard_error(tmp_path):
    meta = make_meta()
    good = tmp_path / "good.parquet"
    write_trajectory_shard(good, meta, make_batch(meta))
    data = good.read_bytes()
    cases = {
        "truncated.parquet": data[: len(data) // 2],
        "random.parquet": np.random.default_rng(0).bytes(4096),
        "empty.parquet": b"",
    }
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
    pq.write_table(pa.table({"a": [1, 2]}), tmp_path / "foreign.parquet")
    write_trajectory_shard(tmp_path / "v2.parquet", make_meta(format_version=2), make_batch(meta))
    for name, reason in [("truncated.parquet", "unreadable"), ("random.parquet", "unreadable"),
                         ("empty.parquet", "unreadable"), ("foreign.parquet", "not a gtl shard"),
                         ("v2.parquet", "format_version 2"), ("missing.parquet", "no such file")]:
        with pytest.raises(ShardError) as err:
            read_trajectory_shard(tmp_path / name)
        assert err.value.path == str(tmp_path / name) and reason in err.value.reason, (name, err.value)


def test_shard_write_refuses_silent_overwrite(tmp_path):
    meta = make_meta()
    path = tmp_path / "shard_00000.parquet"
    a, b = make_batch(meta, seed=1), make_batch(meta, seed=2)
    write_trajectory_shard(path, meta, a)
    write_trajectory_shard(path, meta, a)  # same content: deterministic bytes, accepted
    with pytest.raises(OverwriteError):
        write_trajectory_shard(path, meta, b)
    assert_batches_equal(read_trajectory_shard(path)[1], a)
    write_trajectory_shard(path, meta, b, overwrite=True)
    assert_batches_equal(read_trajectory_shard(path)[1], b)


# ------------------------------------------------------------------ run dir

CONFIG = {"problem": {"name": "swingup"}, "gtl": {"rho": 1.0, "iterations": 3}, "seed": 0}


def test_run_dir_layout_and_create(tmp_path):
    run = RunDir(tmp_path / "run")
    assert run.trajectories_dir(3) == tmp_path / "run" / "iter_003" / "trajectories"
    assert run.shard_path(0, "tasks", 7).name == "shard_00007.parquet"
    assert run.checkpoint_path(1).name == "checkpoint.pt" and run.evaluation_dir().name == "evaluation"
    with pytest.raises(RunDirError, match="no manifest.json"):
        run.load()
    run.create(CONFIG, "seed: 0\n")
    assert (run.root / "config.yaml").read_text() == "seed: 0\n"
    assert run.create(json.loads(json.dumps(CONFIG)), "seed: 0\n")["config"] == CONFIG  # resume: same config
    changed = dict(CONFIG, seed=1, gtl={"rho": 2.0, "iterations": 3})
    with pytest.raises(RunDirError, match=r"differing keys: \['gtl', 'seed'\]"):
        run.create(changed, "")


def test_record_and_complete_shards(tmp_path):
    run = RunDir(tmp_path)
    run.create(CONFIG, "")
    meta = make_meta()
    path = run.shard_path(0, "trajectories", 0)
    assert run.prepare_shard(0, "trajectories", path) is True
    write_trajectory_shard(path, meta, make_batch(meta))
    assert not run.shard_is_complete(0, "trajectories", path)  # written but not recorded
    entry = run.record_shard(0, "trajectories", path, rows=N, extra={"solve_cpu_s": 1.5})
    assert entry["sha256"] == sha256_file(path) and run.shard_entry(path)["rows"] == N
    assert list(run.shards()) == ["iter_000/trajectories/shard_00000.parquet"]
    before = (run.root / "manifest.json").read_bytes()
    assert run.record_shard(0, "trajectories", path, rows=N, extra={"solve_cpu_s": 1.5}) == entry
    assert (run.root / "manifest.json").read_bytes() == before, "re-recording a finished shard rewrote the manifest"
    assert run.shard_is_complete(0, "trajectories", path)
    assert not run.shard_is_complete(1, "trajectories", path) and not run.shard_is_complete(0, "tasks", path)
    assert run.prepare_shard(0, "trajectories", path) is False
    # corrupt it (same size): no longer complete; prepare moves it aside so the rewrite is allowed
    data = bytearray(path.read_bytes())
    data[100] ^= 0xFF
    path.write_bytes(bytes(data))
    assert not run.shard_is_complete(0, "trajectories", path)
    assert run.prepare_shard(0, "trajectories", path) is True
    assert not path.exists() and len(list(path.parent.glob("shard_00000.parquet.stale-*"))) == 1
    write_trajectory_shard(path, meta, make_batch(meta, seed=5))
    run.record_shard(0, "trajectories", path, rows=N)
    assert run.shard_is_complete(0, "trajectories", path)
    with pytest.raises(RunDirError, match="outside the run directory"):
        run.record_shard(0, "tasks", tmp_path.parent / "elsewhere.parquet", rows=1)


def test_iteration_states(tmp_path):
    run = RunDir(tmp_path)
    run.create(CONFIG, "")
    assert run.next_iteration() == 0 and run.completed_iterations() == []
    run.set_iteration_state(0, "solving", n_tasks=20)
    run.set_iteration_state(0, "training")
    it = run.set_iteration_state(0, "done", train_s=3.5)
    assert [h["state"] for h in it["history"]] == ["solving", "training", "done"]
    assert it["n_tasks"] == 20 and it["train_s"] == 3.5
    run.set_iteration_state(2, "done")
    assert run.completed_iterations() == [0, 2] and run.next_iteration() == 1
    assert run.iteration_state(1) is None and run.iteration_state(2) == "done"
    with pytest.raises(RunDirError, match="not JSON-serialisable"):
        run.set_iteration_state(1, "solving", bad=object())


def _worker_records(args):
    root, w = args
    run = RunDir(root)
    for s in range(5):
        path = run.shard_path(0, "trajectories", 10 * w + s)
        atomic_write_bytes(path, f"worker {w} shard {s}".encode(), overwrite=False)
        run.record_shard(0, "trajectories", path, rows=s + 1, extra={"worker": w})
    return w


def test_concurrent_record_shard_loses_nothing(tmp_path):
    run = RunDir(tmp_path)
    run.create(CONFIG, "")
    with multiprocessing.get_context("fork").Pool(4) as pool:
        assert sorted(pool.map(_worker_records, [(str(tmp_path), w) for w in range(4)])) == [0, 1, 2, 3]
    shards = run.shards(iteration=0, kind="trajectories")
    assert len(shards) == 20
    assert all(run.shard_is_complete(0, "trajectories", run.root / rel) for rel in shards)
    assert sorted(e["extra"]["worker"] for e in shards.values()) == sorted([0, 1, 2, 3] * 5)


# ------------------------------------------------------------------ inspect

def _build_run(root):
    run = RunDir(root)
    run.create(CONFIG, "")
    meta0, meta1 = make_meta(0), make_meta(1, rho=1.0)
    for s in range(2):
        b0 = make_batch(meta0, seed=s, id0=10 * s)
        for kind, write, batch in [("tasks", write_task_shard, TaskBatch(b0.task_id, 0, b0.tau)),
                                   ("trajectories", write_trajectory_shard, b0)]:
            path = run.shard_path(0, kind, s)
            write(path, meta0, batch)
            run.record_shard(0, kind, path, rows=N)
    run.set_iteration_state(0, "done")
    b1 = make_batch(meta1, guided=True, seed=9)
    path = run.shard_path(1, "trajectories", 0)
    write_trajectory_shard(path, meta1, b1)
    run.record_shard(1, "trajectories", path, rows=N)
    run.set_iteration_state(1, "solving")
    return run


def test_summarize_shard_and_run(tmp_path):
    run = _build_run(tmp_path / "run")
    shard = run.shard_path(0, "trajectories", 0)
    d = summarize(shard)
    batch = read_trajectory_shard(shard)[1]
    assert d["kind"] == "trajectories" and d["rows"] == N and d["shards"] == 1
    assert d["outcome"] == {"acceptable": 1, "failed": 1, "solved": 3}
    assert d["start"] == {"cold": 2, "cold_fallback": 1, "warm": 2}
    assert d["status"]["Solve_Succeeded"] == 4
    assert d["solve_time_s"]["max"] == pytest.approx(batch.solve_time_s.max())
    assert d["solve_time_s"]["p50"] == pytest.approx(np.median(batch.solve_time_s))
    assert d["guide_distance"] is None and not d["guided"]
    assert d["tau"]["mass"]["min"] == pytest.approx(batch.tau[:, 1].min()) and d["tau"]["mass"]["unit"] == "kg"
    assert "X" in [c["name"] for c in d["schema"]["columns"]] and d["schema"]["metadata"]["problem"] == "swingup"
    text = format_summary(d)
    assert "solve time (CPU s)" in text and f"X:double[{L_T},{P}]" in text

    r = summarize(run.root)
    json.dumps(r)  # plain JSON
    assert r["states"] == {"0": "done", "1": "solving"} and r["next_iteration"] == 1
    it0 = r["iterations"]["0"]
    assert it0["trajectories"]["rows"] == 2 * N and it0["trajectories"]["shards"] == 2
    assert it0["tasks"]["rows"] == 2 * N and it0["trajectories"]["outcome"]["solved"] == 6
    assert r["iterations"]["1"]["trajectories"]["guide_distance"]["n"] == N
    assert r["checksums"]["checked"] == 6 and r["checksums"]["ok"] == 6 and not r["checksums"]["mismatched"]  # 5 files + config.yaml

    # corrupt one shard, drop an unrecorded one: both reported, at run and iteration level
    victim = run.shard_path(0, "tasks", 1)
    victim.write_bytes(victim.read_bytes()[:-10])
    atomic_write_bytes(run.shard_path(0, "trajectories", 9), b"junk")
    r = summarize(run.root)
    assert r["checksums"]["mismatched"] == ["iter_000/tasks/shard_00001.parquet"]
    assert r["checksums"]["unrecorded"] == ["iter_000/trajectories/shard_00009.parquet"]
    it0 = summarize(run.iteration_dir(0))
    assert it0["state"] == "done" and it0["checksums"]["ok"] == 3
    assert {e["path"] for e in it0["errors"]} == {str(victim), str(run.shard_path(0, "trajectories", 9))}
    assert it0["tasks"]["rows"] == N  # the readable shard still counts
    text = format_summary(r)
    assert "1 mismatched" in text and "iteration 1 [solving]" in text and "guide distance" in text
    assert "iter_000/tasks/shard_00001.parquet" in format_summary(it0)


# ------------------------------------------------------------------ mcap

def test_mcap_round_trip(tmp_path):
    from mcap.reader import make_reader

    from storage import read_mcap_joint_states, write_mcap_shard

    meta = make_meta()
    batch = make_batch(meta)
    batch.X[1, 7, 0] = np.nan  # non-finite -> JSON null -> NaN
    path = tmp_path / "shard_00000.mcap"
    write_mcap_shard(path, meta, batch)
    got = read_mcap_joint_states(path)
    assert sorted(got) == batch.task_id.tolist()
    for r, tid in enumerate(batch.task_id):
        g = got[int(tid)]
        t = np.arange(L_T) * batch.T[r] / (L_T - 1)
        np.testing.assert_allclose(g["t"], t, atol=1e-9, rtol=0)
        assert g["t"][0] == 0.0 and g["name"] == ["x", "theta"]
        np.testing.assert_array_equal(g["position"], batch.X[r][:, :2])  # JSON floats are exact
        np.testing.assert_array_equal(g["velocity"], batch.X[r][:, 2:])
        np.testing.assert_array_equal(g["control"], batch.U[r])
        assert g["effort"].shape == (L_T, 0)  # 1 control for 2 joints: under-actuated, no effort
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert {c.topic for c in summary.channels.values()} == {f"/trajectory/{i}" for i in range(N)}
    (schema,) = summary.schemas.values()
    assert schema.encoding == "jsonschema" and schema.name == "foxglove.JointStates"
    assert "position" in json.loads(schema.data)["properties"]["joints"]["items"]["properties"]
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}
    assert summary.statistics.message_count == N * L_T
    assert summarize(path)["trajectories"] == N

    # explicit position names, fully actuated -> effort is U
    meta2 = ShardMeta(problem="arm", param_names=["a"], param_units=["rad"], state_names=["qd", "q"],
                      control_names=["u"], L_T=L_T, iteration=0, position_names=["q"])
    b = make_batch(make_meta(), n=2)
    b2 = TrajectoryBatch(**{**{k: getattr(b, k) for k in TrajectoryBatch._SPEC}, "iteration": 0,
                            "tau": b.tau[:, :1], "X": b.X[:, :, :2]})
    write_mcap_shard(tmp_path / "arm.mcap", meta2, b2)
    g = read_mcap_joint_states(tmp_path / "arm.mcap")[1]
    np.testing.assert_array_equal(g["position"][:, 0], b2.X[1, :, 1])
    np.testing.assert_array_equal(g["velocity"][:, 0], b2.X[1, :, 0])
    np.testing.assert_array_equal(g["effort"], b2.U[1])

    with pytest.raises(OverwriteError):
        write_mcap_shard(path, meta, make_batch(meta, seed=3))
    (tmp_path / "bad.mcap").write_bytes(path.read_bytes()[:200])
    with pytest.raises(ShardError):
        read_mcap_joint_states(tmp_path / "bad.mcap")
    with pytest.raises(ShardError):
        read_mcap_joint_states(tmp_path / "missing.mcap")
