"""Faults and bad input, each with real processes: corrupt shards, corrupt or missing targets, two
commands on one run, stale temporaries, corrupt MCAP side files, killed processes, bad configs and
bad arguments. A user-facing failure is exit status 2 and one line on stderr naming the field or
file, never a traceback, and a refused new run leaves nothing behind.
"""
import copy
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from storage import CorruptShardError, RunDir, read_task_shard, read_trajectory_shard, sha256_file, summarize
from tests.conftest import ROOT, TINY_SWINGUP

pytestmark = pytest.mark.slow

PARAMS = ("pole_mass", "pole_length", "T_min", "T_max", "initial_angle")
IN_RANGE = {"pole_mass": 0.3, "pole_length": 0.5, "T_min": 1.5, "T_max": 2.0, "initial_angle": 0.1}


def _env(**extra) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": "1", **extra}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *[p for p in [os.environ.get("PYTHONPATH")] if p]])
    return env


def _cmd(*args) -> list[str]:
    return [sys.executable, "-m", "gtl_pipeline.cli", *map(str, args)]


def _gtl(*args, env=None, cwd=ROOT, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run(_cmd(*args), capture_output=True, text=True, env=env or _env(), cwd=cwd, timeout=timeout)


def _ok(proc) -> subprocess.CompletedProcess:
    assert proc.returncode == 0, proc.stderr
    return proc


def _refused(proc, *names) -> str:
    """Exit 2, one stderr line, no traceback, naming every one of `names`; returns the line."""
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr and len(lines) == 1, proc.stderr
    for name in names:
        assert str(name) in lines[0], (name, lines[0])
    return lines[0]


def _flip(path: Path, offset: int, mask: int = 0x01) -> bytes:
    data = bytearray(path.read_bytes())
    data[offset] ^= mask
    path.write_bytes(bytes(data))
    return bytes(data)


def _write_config(path: Path, cfg: dict) -> Path:
    path.write_text(yaml.safe_dump(cfg))
    return path


def _tiny(**sections) -> dict:
    cfg = copy.deepcopy(TINY_SWINGUP)
    for key, value in sections.items():
        cfg[key] = {**cfg.get(key, {}), **value}
    return cfg


def _listing(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*")}


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """One finished iteration 0 of the tiny swing-up, made by `gtl iteration` in an empty working
    directory with HOME and TMPDIR of its own (so that a write outside the run would show)."""
    base = tmp_path_factory.mktemp("finished")
    cfg_dir, work = base / "cfg", base / "work"
    for d in (cfg_dir, work, work / "home", work / "tmp"):
        d.mkdir()
    cfg = _write_config(cfg_dir / "tiny.yaml", _tiny(gtl={"shard_size": 4}))  # 3 shards of each kind
    cfg_before = _listing(cfg_dir)
    env = _env(HOME=str(work / "home"), TMPDIR=str(work / "tmp"), MPLCONFIGDIR=str(work / "home" / "mpl"))
    _ok(_gtl("iteration", "--config", cfg, "--run-dir", "R", "--no-progress", env=env, cwd=work))
    return {"run": work / "R", "config": cfg, "work": work, "cfg_dir": cfg_dir, "cfg_before": cfg_before}


def _copy_run(finished, tmp_path) -> RunDir:
    dest = tmp_path / "R"
    shutil.copytree(finished["run"], dest)
    return RunDir(dest)


def test_no_write_outside_the_run_directory(finished):
    work = finished["work"]
    outside = {p for p in _listing(work) if p.split("/")[0] not in ("R", "tmp")}
    assert outside == {"home"}  # the working directory and HOME: untouched
    # TMPDIR: torch.optim makes an empty torchinductor_<user> folder there on import; no file is written
    assert not [p for p in (work / "tmp").rglob("*") if not p.is_dir()]
    assert _listing(finished["cfg_dir"]) == finished["cfg_before"]  # the config file was only read
    rd = RunDir(finished["run"])
    assert rd.completed_iterations() == [0]
    assert not list(finished["run"].rglob("*.tmp"))


# ------------------------------------------------------------------------------- 1. corrupt shards
def test_flipped_trajectory_byte_refused_by_train_then_repaired(finished, tmp_path):
    rd = _copy_run(finished, tmp_path)
    shard = rd.trajectories_dir(0) / "shard_00001.parquet"
    checkpoint = sha256_file(rd.checkpoint_path(0))
    corrupt = _flip(shard, shard.stat().st_size // 3)

    line = _refused(_gtl("train", "--run-dir", rd.root, "--iteration", 0), shard)
    assert "checksum" in line
    assert sha256_file(rd.checkpoint_path(0)) == checkpoint  # nothing was trained on it

    _ok(_gtl("iteration", "--run-dir", rd.root, "--no-progress"))
    (stale,) = shard.parent.glob("shard_00001.parquet.stale-*")
    assert stale.read_bytes() == corrupt  # moved aside, not lost
    rd.verify(shard)  # re-solved and recorded anew
    assert sorted(read_trajectory_shard(shard)[1].task_id) == sorted(read_task_shard(rd.tasks_dir(0) / shard.name)[1].task_id)
    assert rd.completed_iterations() == [0, 1]
    assert summarize(rd.root)["checksums"]["mismatched"] == []


def test_random_single_byte_flips_are_always_detected(finished, tmp_path):
    """Every finished file of the run (tasks, trajectories, MCAP, targets, checkpoint), flipped at its
    first and last byte, its middle and random offsets, is refused before anyone reads it."""
    rd = _copy_run(finished, tmp_path)
    rng = np.random.default_rng(7)
    entries = rd.shards()
    assert {e["kind"] for e in entries.values()} >= {"tasks", "trajectories", "targets", "mcap", "checkpoint"}
    for rel, entry in entries.items():
        path = rd.root / rel
        original = path.read_bytes()
        n = len(original)
        for offset in sorted({0, 1, n // 2, n - 1, *rng.integers(0, n, 3).tolist()}):
            _flip(path, int(offset), int(rng.integers(1, 256)))
            with pytest.raises(CorruptShardError, match=str(path)):
                rd.verify(path)
            assert not rd.shard_is_complete(entry["iteration"], entry["kind"], path)
            if entry["kind"] in ("tasks", "trajectories", "targets"):
                with pytest.raises(CorruptShardError):
                    rd.shards_of(entry["iteration"], entry["kind"]).verified()
            if entry["kind"] == "checkpoint":
                with pytest.raises(CorruptShardError):
                    rd.checkpoint(0)
            path.write_bytes(original)
        rd.verify(path)
    assert summarize(rd.root)["checksums"]["mismatched"] == []


# ------------------------------------------------------------------------- 2. corrupt or missing targets
def test_corrupt_truncated_and_deleted_targets_are_republished(finished, tmp_path):
    """Iteration 0's published targets: shard 0 with a flipped byte, shard 1 truncated, shard 2
    deleted. The next `gtl iteration` republishes all three from W^0 and solves every task against them."""
    rd = _copy_run(finished, tmp_path)
    flipped, truncated, deleted = (rd.targets_dir(0) / f"shard_{i:05d}.parquet" for i in range(3))
    good = {p: sha256_file(p) for p in (flipped, truncated, deleted)}
    _flip(flipped, flipped.stat().st_size // 2, 0x40)
    truncated.write_bytes(truncated.read_bytes()[: truncated.stat().st_size // 2])
    deleted.unlink()

    _ok(_gtl("iteration", "--run-dir", rd.root, "--no-progress"))
    assert rd.completed_iterations() == [0, 1]
    for path, sha in good.items():
        rd.verify(path)
        assert sha256_file(path) == sha  # W^0 republished the same targets
        assert bool(list(path.parent.glob(f"{path.name}.stale-*"))) == (path != deleted)  # the bad ones kept aside
    # iteration 1 solved every task W^0 published, against the republished targets
    targets = [b for _, b in rd.shards_of(0, "targets").read_tasks()]
    want_ids = np.concatenate([t.task_id for t in targets])
    solved = rd.shards_of(1, "trajectories").read_trajectories()
    assert len(want_ids) == len(solved) == TINY_SWINGUP["gtl"]["n_tasks"]
    assert sorted(solved.task_id.tolist()) == sorted(want_ids.tolist())
    np.testing.assert_array_equal(solved.Z_X[np.argsort(solved.task_id)],
                                  np.concatenate([t.Z_X for t in targets])[np.argsort(want_ids)])


# ----------------------------------------------------------------------------------- 3. the run lock
def test_two_iterations_on_one_run_dir_one_refuses(tmp_path):
    """Two real `gtl iteration` processes on one run directory: the second refuses at once, naming
    the first's pid; only one of them solves anything."""
    cfg = _write_config(tmp_path / "cfg.yaml", _tiny(gtl={"n_tasks": 24, "shard_size": 4}))
    run = tmp_path / "R"
    first = subprocess.Popen(_cmd("iteration", "--config", cfg, "--run-dir", run, "--no-progress"), env=_env(),
                             cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and f'"pid": {first.pid}' not in _read(run / ".run.lock"):
            assert first.poll() is None, first.communicate()
            time.sleep(0.05)
        t0 = time.perf_counter()
        second = _gtl("iteration", "--config", cfg, "--run-dir", run, "--no-progress")
        refused_in = time.perf_counter() - t0
        still_running = first.poll() is None
        _refused(second, run, f"pid {first.pid}")
        out, err = first.communicate(timeout=300)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 0, err
    assert still_running, "the first iteration ended before the second was refused: make it bigger"
    assert refused_in < 30  # it did not wait for the lock (nor solve anything)
    rd = RunDir(run)
    assert rd.completed_iterations() == [0]
    ids = rd.shards_of(0, "trajectories").read_trajectories().task_id
    assert len(ids) == len(set(ids.tolist())) == 24
    assert _read(run / ".run.lock") == ""  # released: the holder's pid is gone from the lock file


def _read(path: Path) -> str:
    try:
        return path.read_text()
    except FileNotFoundError:
        return ""


def test_every_writing_command_refuses_a_locked_run_and_a_killed_holder_frees_it(finished, tmp_path):
    rd = _copy_run(finished, tmp_path)
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom storage import RunDir\n"
                               "with RunDir(sys.argv[1]).exclusive():\n    print('held', flush=True)\n"
                               "    time.sleep(600)\n", str(rd.root)],
                              env=_env(), cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        commands = [("iteration", "--run-dir", rd.root, "--no-progress"),
                    ("run", "--run-dir", rd.root, "--no-progress"),
                    ("train", "--run-dir", rd.root, "--iteration", 0),
                    ("evaluate", "--run-dir", rd.root, "--json"),
                    ("solve", "--config", finished["config"], "--tasks", 2, "--out", rd.root, "--json")]
        procs = [subprocess.Popen(_cmd(*c), env=_env(), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True) for c in commands]
        for proc in procs:
            out, err = proc.communicate(timeout=120)
            _refused(subprocess.CompletedProcess(proc.args, proc.returncode, out, err), rd.root, f"pid {holder.pid}")
        assert holder.poll() is None
        before = json.loads(rd.manifest_path.read_text())
        assert rd.manifest_path.read_text() and before["iterations"].keys() == {"0"}  # nobody wrote
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    with rd.exclusive():  # the kernel dropped the dead holder's lock
        pass


# -------------------------------------------- 4. stale temporaries, 5. MCAP side files (one resume)
def test_resume_removes_stale_temporaries_and_rewrites_a_flipped_mcap(finished, tmp_path):
    """Writers killed mid-write leave `.<name>.<random>.tmp` files; a finished MCAP gets a flipped
    byte. The next `gtl iteration` (under the run lock) removes the temporaries nobody holds open,
    rewrites the MCAP from its verified Parquet shard (the bad one kept aside), then goes on."""
    from storage import read_mcap_joint_states

    rd = _copy_run(finished, tmp_path)
    killed_writer = ("import os, signal, sys\nfrom storage.atomic import atomic_path\n"
                     "with atomic_path(sys.argv[1]) as tmp:\n    tmp.write_bytes(b'x' * int(sys.argv[2]))\n"
                     "    os.kill(os.getpid(), signal.SIGKILL)\n")
    for target, size in ((rd.trajectories_dir(0) / "shard_00007.parquet", 5000), (rd.manifest_path, 0),
                         (rd.checkpoint_path(0), 0)):
        proc = subprocess.run([sys.executable, "-c", killed_writer, str(target), str(size)], env=_env(), cwd=ROOT)
        assert proc.returncode == -signal.SIGKILL
    stale = sorted(rd.root.rglob(".*.tmp"))
    assert len(stale) == 3 and {p.stat().st_size for p in stale} == {0, 5000}
    live_tmp = rd.trajectories_dir(0) / ".shard_00009.parquet.live1234.tmp"
    live = subprocess.Popen([sys.executable, "-c", "import sys, time\nf = open(sys.argv[1], 'wb')\n"
                             "print('open', flush=True)\ntime.sleep(600)\n", str(live_tmp)],
                            stdout=subprocess.PIPE, text=True)
    mcap = rd.trajectories_dir(0) / "shard_00000.mcap"
    corrupt = _flip(mcap, mcap.stat().st_size // 2, 0x08)
    assert summarize(rd.root)["checksums"]["mismatched"] == ["iter_000/trajectories/shard_00000.mcap"]
    try:
        assert live.stdout.readline().strip() == "open"
        _ok(_gtl("iteration", "--run-dir", rd.root, "--no-progress"))
        assert not any(p.exists() for p in stale)
        assert live_tmp.exists()  # a live writer holds it open: not stale
    finally:
        live.kill()
        live.wait()
    after = json.loads(_ok(_gtl("inspect", rd.root, "--json")).stdout)
    assert after["checksums"]["mismatched"] == [] and after["checksums"]["missing"] == []
    assert after["completed_iterations"] == [0, 1]
    (aside,) = mcap.parent.glob("shard_00000.mcap.stale-*")
    assert aside.read_bytes() == corrupt
    rd.verify(mcap)
    assert len(read_mcap_joint_states(mcap)) == 4


# ------------------------------------------------------------------------------ killed orchestrator
def test_sigkilled_orchestrator_loses_and_duplicates_no_task(tmp_path):
    n = 16
    cfg = _write_config(tmp_path / "cfg.yaml", _tiny(gtl={"n_tasks": n, "shard_size": 2}))
    run = tmp_path / "R"
    proc = subprocess.Popen(_cmd("iteration", "--config", cfg, "--run-dir", run, "--no-progress"), env=_env(),
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            if (run / "manifest.json").exists() and RunDir(run).shards(0, "trajectories"):
                break
            time.sleep(0.02)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    rd = RunDir(run)
    assert rd.completed_iterations() == []
    _ok(_gtl("iteration", "--run-dir", run, "--no-progress"))
    assert rd.completed_iterations() == [0]
    ids = rd.shards_of(0, "trajectories").read_trajectories().task_id.tolist()
    tasks = np.concatenate([b.task_id for _, b in rd.shards_of(0, "tasks").read_tasks()]).tolist()
    assert len(ids) == len(set(ids)) == n and sorted(ids) == sorted(tasks)
    checks = summarize(run)["checksums"]
    assert checks["mismatched"] == checks["missing"] == checks["unrecorded"] == []
    assert not list(run.rglob("*.tmp"))


# ------------------------------------------------------------------------------------ 6. bad input
BAD_CONFIGS = [
    ("gtl.seed", "abc"), ("gtl.seed", -1), ("gtl.n_tasks", True), ("gtl.rho", "abc"), ("gtl.rho", float("inf")),
    ("gtl.rho", float("nan")), ("gtl", [1, 2]), ("gtl", "gtl"), ("problem", [1, 2]), ("network", "wide"),
    ("training", [1]), ("execution", "local"), ("evaluation", [3]), ("problem.force_max", "abc"),
    ("problem.intervals", "30"), ("problem.task_space.pole_mass", ["a", 1]), ("problem.task_space.T_max", "2"),
    ("problem.task_space", [1, 2]), ("problem.task_space", "pole_mass"),
]


@pytest.mark.parametrize("field, value", BAD_CONFIGS, ids=[f"{f}={v!r}" for f, v in BAD_CONFIGS])
def test_bad_config_is_one_line_and_writes_nothing(tmp_path, field, value):
    cfg = copy.deepcopy(TINY_SWINGUP)
    *path, last = field.split(".")
    node = cfg
    for p in path:
        node = node[p]
    node[last] = value
    bad = _write_config(tmp_path / "bad.yaml", cfg)
    run = tmp_path / "R"
    _refused(_gtl("iteration", "--config", bad, "--run-dir", run, "--no-progress"), field)
    assert not run.exists()


def test_rho_infinity_is_refused_as_written_in_yaml(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(TINY_SWINGUP).replace("rho: 1.0", "rho: .inf"))
    assert "rho: .inf" in bad.read_text()
    _refused(_gtl("iteration", "--config", bad, "--run-dir", tmp_path / "R", "--no-progress"), "gtl.rho")
    assert not (tmp_path / "R").exists()


def _tau(**changes) -> list[str]:
    out = []
    for name, value in {**IN_RANGE, **changes}.items():
        out += ["--tau", f"{name}={value}"]
    return out


@pytest.mark.parametrize("args, names", [
    (_tau(initial_angle="abc"), ["--tau initial_angle", "'abc'"]),
    (_tau(initial_angle="nan"), ["--tau initial_angle", "finite"]),
    (_tau(pole_mass="inf"), ["--tau pole_mass", "finite"]),
    (_tau(initial_angle=5.0), ["--tau initial_angle", "[-0.5, 0.5]", "--allow-extrapolation"]),
    (_tau(pole_length=0.1), ["--tau pole_length", "[0.45, 0.6]"]),
    (_tau() + ["--tau", "pole_mass=0.25"], ["--tau pole_mass", "more than once"]),
    (_tau() + ["--tau", "spin=1"], ["--tau", "spin"]),
    (["--tau", "pole_mass"], ["--tau", "name=value"]),
])
def test_predict_refuses_bad_tasks(finished, args, names):
    ckpt = finished["run"] / "iter_000" / "checkpoint.pt"
    _refused(_gtl("predict", "--checkpoint", ckpt, *args, "--json"), *names)


def test_predict_in_range_and_extrapolation_allowed(finished, tmp_path):
    ckpt = finished["run"] / "iter_000" / "checkpoint.pt"
    res = json.loads(_ok(_gtl("predict", "--checkpoint", ckpt, *_tau(), "--json")).stdout)  # strict JSON
    assert res["in_training_range"] is True and np.all(np.isfinite(res["X"]))
    res = json.loads(_ok(_gtl("predict", "--checkpoint", ckpt, *_tau(initial_angle=0.7), "--allow-extrapolation",
                              "--json")).stdout)
    assert res["in_training_range"] is False
    # a checkpoint from before the task ranges were stored: predicts, and says the range is unknown
    from gtl_pipeline.training import load_checkpoint, save_checkpoint

    net, meta = load_checkpoint(ckpt)
    old = save_checkpoint(tmp_path / "old.pt", net, {k: meta[k] for k in ("problem", "state_names", "param_names")})
    proc = _ok(_gtl("predict", "--checkpoint", old, *_tau(initial_angle=0.7), "--json"))
    assert json.loads(proc.stdout)["in_training_range"] is None and "range" in proc.stderr and "unknown" in proc.stderr


class _Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_non_checkpoints_and_crafted_pickles_are_refused(finished, tmp_path):
    import torch

    from gtl_pipeline.training import load_checkpoint
    from storage import CheckpointError

    marker = tmp_path / "code_ran"
    crafted = tmp_path / "crafted.pt"
    torch.save({"format": "gtl-trajectory-net", "payload": _Payload(marker)}, crafted)
    raw = tmp_path / "raw.pkl"
    raw.write_bytes(pickle.dumps({"payload": _Payload(marker)}))
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint\n")
    for path in (crafted, text):
        _refused(_gtl("predict", "--checkpoint", path, *_tau()), path.name, "not a checkpoint")
    for path in (crafted, raw, text, finished["config"], finished["run"] / "iter_000/tasks/shard_00000.parquet"):
        with pytest.raises(CheckpointError, match="not a checkpoint"):
            load_checkpoint(path)
    assert not marker.exists()  # weights_only=True never ran the pickle's code


def test_inspect_paths(finished, tmp_path):
    run = finished["run"]
    rel = json.loads(_ok(_gtl("inspect", "iter_000", "--json", cwd=run)).stdout)  # relative iteration path
    assert rel["kind"] == "iteration" and rel["checksums"]["mismatched"] == [] and rel["state"] == "done"
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "notes.txt").write_text("hello")
    _refused(_gtl("inspect", tmp_path / "plain"), "plain", "not a run directory")
    (tmp_path / "plain" / "iter_002").mkdir()
    _refused(_gtl("inspect", tmp_path / "plain" / "iter_002"), "iter_002")


def test_worker_refuses_a_binary_config(finished, tmp_path):
    shard = finished["run"] / "iter_000" / "tasks" / "shard_00000.parquet"
    for name, data in (("random.yaml", np.random.default_rng(0).bytes(4096)),
                       ("nul.yaml", b"problem:\x00\x01\x02 {name: swingup}\n"),
                       ("ckpt.yaml", (finished["run"] / "iter_000" / "checkpoint.pt").read_bytes())):
        path = tmp_path / name
        path.write_bytes(data)
        _refused(_gtl("worker", "solve-shard", shard, "--out", tmp_path / "out.parquet", "--config", path), name)
    assert not (tmp_path / "out.parquet").exists()


@pytest.mark.parametrize("problem, names", [
    ("swingup_broken", ["shards failed", "shard 00000", "deliberately broken"]),  # DispatchError
    ("swingup_hopeless", ["iteration 0", "only 0 successful solves"]),  # NotEnoughSolvesError
])
def test_failed_solves_are_one_line(tmp_path, problem, names):
    """Workers that raise (a broken problem plugin) and solves that all fail end the command with one line."""
    cfg = _tiny(problem={"name": problem}, gtl={"n_tasks": 4, "shard_size": 2})
    path = _write_config(tmp_path / "cfg.yaml", cfg)
    proc = _gtl("iteration", "--config", path, "--run-dir", tmp_path / "R", "--no-progress",
                env=_env(GTL_PROBLEM_PLUGINS="tests.faulty_problems"))
    _refused(proc, *names)


def test_only_yaml_safe_load():
    offenders = []
    for folder in ("gtl_pipeline", "orchestrator", "storage", "workers", "benchmarks", "tests"):
        for path in (ROOT / folder).rglob("*.py"):
            text = path.read_text()
            for bad in ("yaml.load(", "yaml.unsafe_load", "yaml.full_load", "yaml.Loader", "UnsafeLoader",
                        "FullLoader", "yaml.load_all("):
                if bad in text and path.name != "test_faults.py":
                    offenders.append(f"{path.relative_to(ROOT)}: {bad}")
    assert offenders == []
