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
    return [sys.executable, "-m", "orchestrator.cli", *map(str, args)]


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


# =================================================================== issue 15: a chain of trust
def _edit_manifest(rd: RunDir, fn) -> None:
    """Change the manifest as someone with write access would (its checksum made to match)."""
    with rd._update() as manifest:
        fn(manifest)


# --------------------------------------------------- defect 4: a run directory cannot run code
@pytest.mark.parametrize("command", ["evaluate", "iteration", "submit"])
def test_shell_options_stored_in_a_run_directory_never_run(finished, tmp_path, command):
    rd = _copy_run(finished, tmp_path)
    marker = tmp_path / "code_ran"
    setup = [f"touch {marker}"]

    def hostile(manifest):
        manifest["config"]["execution"] = {"executor": "slurm", "workers": 1,
                                           "options": {"cluster": "local", "setup": setup, "poll_s": 0.1}}
    _edit_manifest(rd, hostile)
    args = {"evaluate": ["evaluate", "--run-dir", rd.root, "--no-control", "--json"],
            "iteration": ["iteration", "--run-dir", rd.root, "--no-progress"],
            "submit": ["submit", "--print-script", "--run-dir", rd.root]}[command]
    _refused(_gtl(*args), "execution.options.setup", "stored config", "--config")
    assert not marker.exists()
    for reader in (["inspect", rd.root], ["validate", rd.trajectories_dir(0)],
                   ["plot", "--shard", rd.trajectories_dir(0) / "shard_00000.parquet", "--out", tmp_path / "t.png"]):
        _ok(_gtl(*reader))  # readers build no executor at all
    assert not marker.exists()


def test_stored_execution_options_marked_and_given_ones_trusted(tiny_config, tmp_path):
    from gtl_pipeline.config import parse_config
    from orchestrator.executors import make_backend
    from orchestrator.run import open_run, with_execution

    cfg_path, _ = tiny_config(execution={"executor": "slurm", "options": {"cluster": "local", "setup": ["true"]}})
    ctx = open_run(tmp_path / "run", cfg_path, show_progress=False)
    assert ctx.cfg.execution.stored_options == {}  # the user's own config: trusted
    stored = parse_config(ctx.rd.config()).execution
    assert set(stored.stored_options) == {"cluster", "setup"}
    with pytest.raises(Exception, match="execution.options.setup"):
        make_backend(stored, tmp_path / "run").create()
    given = with_execution(parse_config(ctx.rd.config()), {"options": {"setup": ["echo mine"]}, "stored_options": {}})
    assert make_backend(given.execution).stored_options == {}
    with pytest.raises(Exception, match="execution.stored_options"):
        parse_config({**ctx.rd.config(), "execution": {"stored_options": {}}})


def test_sbatch_options_refuse_control_characters():
    from gtl_pipeline.checks import ConfigError
    from orchestrator.executors.slurm import check_options

    for options, field in (({"partition": "cpu\ntouch /tmp/x"}, "partition"),
                           ({"additional": {"constraint": "a\nb"}}, "additional.constraint")):
        with pytest.raises(ConfigError, match=field):
            check_options({"cluster": "local", **options})


# ------------------------------------- defects 2, 3: a lost or corrupt manifest, and its recovery
def test_deleted_manifest_is_refused_in_one_line_and_repaired(finished, tmp_path):
    rd = _copy_run(finished, tmp_path)
    config_before = (rd.root / "config.yaml").read_bytes()
    listing = _listing(rd.root)
    rd.manifest_path.unlink()
    (rd.root / "manifest.json.prev").unlink()
    for args in (["iteration", "--run-dir", rd.root, "--no-progress"], ["evaluate", "--run-dir", rd.root],
                 ["inspect", rd.root / "iter_000"]):
        if args[0] != "inspect":
            _refused(_gtl(*args), "no manifest.json", "gtl repair")
    assert (rd.root / "config.yaml").read_bytes() == config_before  # not overwritten by a default run
    assert {p for p in _listing(rd.root) if "stale" in p} == set()  # nothing moved aside
    assert _listing(rd.root) - {".run.lock", ".manifest.lock"} <= listing
    assert "rebuilt" in _ok(_gtl("repair", rd.root)).stdout
    assert rd.completed_iterations() == [0]
    assert summarize(rd.root)["checksums"]["mismatched"] == []
    _ok(_gtl("iteration", "--run-dir", rd.root, "--no-progress"))
    assert rd.completed_iterations() == [0, 1]


@pytest.mark.parametrize("fault", ["bit", "truncated", "garbage"])
def test_corrupt_manifest_is_caught_and_the_previous_version_restored(finished, tmp_path, fault):
    rd = _copy_run(finished, tmp_path)
    text = rd.manifest_path.read_text()
    assert '"n_tasks": 12' in text
    bad = {"bit": text.replace('"n_tasks": 12', '"n_tasks": 13', 1), "truncated": text[: len(text) // 2],
           "garbage": "{" + "x" * 50}[fault]
    rd.manifest_path.write_text(bad)
    _refused(_gtl("iteration", "--run-dir", rd.root, "--no-progress"), "manifest", "gtl repair")
    _refused(_gtl("inspect", rd.root), "manifest")
    assert "previous version" in _ok(_gtl("repair", rd.root)).stdout
    assert rd.config()["gtl"]["n_tasks"] == 12
    assert "intact" in _ok(_gtl("repair", rd.root)).stdout


def test_manifest_entries_outside_the_run_are_refused(finished, tmp_path):
    rd = _copy_run(finished, tmp_path)
    outside = tmp_path / "elsewhere.parquet"
    outside.write_bytes(b"x")

    def point_out(manifest):
        manifest["shards"]["../elsewhere.parquet"] = {"iteration": 0, "kind": "tasks", "rows": 1, "bytes": 1,
                                                      "sha256": sha256_file(outside), "extra": {}, "time": "t"}
    _edit_manifest(rd, point_out) if False else None
    manifest = json.loads(rd.manifest_path.read_text())
    point_out(manifest)
    from storage.run_dir import manifest_checksum

    manifest["checksum"] = manifest_checksum(manifest)
    rd.manifest_path.write_text(json.dumps(manifest))
    _refused(_gtl("inspect", rd.root), "outside the run directory")


# ------------------------------------------------------ defect 6: readers that skip the check
FILE_KINDS = {"trajectories": "iter_000/trajectories/shard_00001.parquet",
              "checkpoint": "iter_000/checkpoint.pt"}
FAULTS = ("flip_first_quarter", "flip_middle", "flip_last", "truncate")
READERS = {"trajectories": [("validate", lambda p, t: ["validate", p]),
                            ("plot", lambda p, t: ["plot", "--shard", p, "--out", t / "fig.png"]),
                            ("inspect", lambda p, t: ["inspect", p])],
           "checkpoint": [("predict", lambda p, t: ["predict", "--checkpoint", p, *_tau(), "--json"])]}
MATRIX = [(kind, fault, name) for kind in FILE_KINDS for fault in FAULTS for name, _ in READERS[kind]]


def _damage(path: Path, fault: str) -> None:
    n = path.stat().st_size
    if fault == "truncate":
        path.write_bytes(path.read_bytes()[: n - 7])
    else:
        _flip(path, {"flip_first_quarter": n // 4, "flip_middle": n // 2, "flip_last": n - 1}[fault], 0x10)


@pytest.mark.parametrize("kind, fault, command", MATRIX, ids=["-".join(m) for m in MATRIX])
def test_every_reader_refuses_a_damaged_file(finished, tmp_path, kind, fault, command):
    """file kind x fault x command: inside the run (the manifest), and as a lone copy (the file's own
    checks: Parquet page checksums and footer, the checkpoint's digest)."""
    rd = _copy_run(finished, tmp_path)
    path = rd.root / FILE_KINDS[kind]
    lone = tmp_path / "lone" / path.name
    lone.parent.mkdir()
    shutil.copyfile(path, lone)
    make = dict(READERS[kind])[command]
    for target in (path, lone):
        _damage(target, fault)
        proc = _gtl(*make(target, tmp_path))
        if command == "inspect" and target == lone:
            if proc.returncode == 0:  # a footer-only summary: the page checksums are checked by a full read
                with pytest.raises(Exception):
                    read_trajectory_shard(target)
            continue
        _refused(proc, target.name)


def test_parquet_page_checksums_catch_flips_in_a_lone_shard(finished, tmp_path):
    """A flipped byte in a shard's data pages reads back as an error, not as changed values."""
    src = finished["run"] / "iter_000" / "trajectories" / "shard_00000.parquet"
    original = read_trajectory_shard(src)[1]
    rng = np.random.default_rng(3)
    n = src.stat().st_size
    changed = 0
    for offset in rng.integers(4, n - 8, 60).tolist():
        path = tmp_path / "s.parquet"
        shutil.copyfile(src, path)
        _flip(path, int(offset), int(rng.integers(1, 256)))
        try:
            batch = read_trajectory_shard(path)[1]
        except Exception:  # noqa: BLE001 - refused: what we want
            continue
        same = all(np.array_equal(getattr(batch, k), getattr(original, k), equal_nan=True) for k in ("X", "U", "tau", "T"))
        changed += not same
    assert changed == 0


def test_lone_checkpoint_carries_its_digest(finished, tmp_path):
    from storage import verify_checkpoint
    from storage.errors import CheckpointError

    ckpt = tmp_path / "c.pt"
    shutil.copyfile(finished["run"] / "iter_000" / "checkpoint.pt", ckpt)
    assert verify_checkpoint(ckpt) is True
    good = ckpt.read_bytes()
    for offset in (0, 100, len(good) // 2, len(good) - 30, len(good) - 1):
        ckpt.write_bytes(good)
        _flip(ckpt, offset, 0x04)
        with pytest.raises(CheckpointError):
            verify_checkpoint(ckpt)


# --------------------------------------------------------------- defect 8: messages that mislead
def test_messages_say_what_to_do(finished, tmp_path):
    rd = _copy_run(finished, tmp_path)
    ckpt = rd.checkpoint_path(0)
    _flip(ckpt, ckpt.stat().st_size // 2)
    line = _refused(_gtl("iteration", "--run-dir", rd.root, "--no-progress"), "checkpoint.pt")
    assert "gtl train" in line and "--iteration 0" in line and "next `gtl iteration`" not in line
    shard = rd.tasks_dir(0) / "shard_00000.parquet"
    line = _refused(_gtl("predict", "--checkpoint", shard, *_tau()), "Parquet")
    assert "could run code" not in line
    line = _refused(_gtl("validate", rd.tasks_dir(0)), "no trajectory shards", "task shards")


# ------------------------------------------------------------------ defect 7: config and input limits
LIMITS = [("gtl.n_tasks", 10**12), ("gtl.n_tasks", 1), ("evaluation.n_tasks", 10**12), ("evaluation.n_boot", 10**12),
          ("training.steps", 10**10), ("execution.max_resends", -1), ("execution.shard_timeout_s", 1e300)]


@pytest.mark.parametrize("field, value", LIMITS, ids=[f"{f}={v!r}" for f, v in LIMITS])
def test_config_limits_are_one_line_and_write_nothing(tmp_path, field, value):
    section, key = field.split(".")
    bad = _write_config(tmp_path / "bad.yaml", _tiny(**{section: {key: value}}))
    _refused(_gtl("iteration", "--config", bad, "--run-dir", tmp_path / "R", "--no-progress"), field)
    assert not (tmp_path / "R").exists()


@pytest.mark.parametrize("text, names", [
    ("gtl:\n  n_tasks: 12\n  n_tasks: 80\n", ["duplicated key", "n_tasks", "first given on line"]),
    ("gtl: {rho: 1.0}\ngtl: {rho: 2.0}\n", ["duplicated key", "gtl"]),
    ("a: &a [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{c}: &{c} [{', '.join([f'*{p}'] * 10)}]\n" for p, c in zip("abcdefgh", "bcdefghi")) + "gtl: {seed: *i}\n",
     ["YAML nodes"]),
])
def test_duplicated_keys_and_alias_bombs_are_refused(tmp_path, text, names):
    base = yaml.safe_dump(_tiny())
    path = tmp_path / "bad.yaml"
    path.write_text(("\n".join(l for l in base.splitlines() if not l.startswith("gtl:") and not l.startswith("  n_tasks")
                               and not l.startswith("  shard_size") and not l.startswith("  rho")) + "\n" + text)
                    if "gtl:" in text else base + text)
    t0 = time.perf_counter()
    _refused(_gtl("iteration", "--config", path, "--run-dir", tmp_path / "R", "--no-progress"), *names)
    assert time.perf_counter() - t0 < 30 and not (tmp_path / "R").exists()


def test_rejected_values_are_shown_truncated():
    from gtl_pipeline.checks import ConfigError, check_int, short_repr

    big = [[list(range(1000))] * 1000] * 1000  # 1e9 elements if printed in full
    t0 = time.perf_counter()
    with pytest.raises(ConfigError) as err:
        check_int("gtl.seed", big)
    assert time.perf_counter() - t0 < 1 and len(str(err.value)) < 200
    assert len(short_repr("x" * 10**6)) <= 80


def _task_shard(tmp_path, tau, ids=None, **extra):
    from storage import ShardMeta, TaskBatch, write_task_shard

    from gtl_pipeline.config import parse_config

    problem = parse_config(copy.deepcopy(TINY_SWINGUP)).make_problem()
    meta = ShardMeta(**problem.describe(), iteration=0, rho=0.0, gamma=1.0)
    tau = np.asarray(tau, dtype=float)
    ids = np.arange(len(tau)) if ids is None else np.asarray(ids)
    batch = TaskBatch(task_id=ids, iteration=0, tau=tau, **extra)
    return problem, meta, batch


GOOD_TAU = [0.3, 0.5, 1.5, 2.0, 0.1]
CRAFTED = [("nan", [[np.nan, 0.5, 1.5, 2.0, 0.1]], None, "pole_mass = nan"),
           ("inf", [[0.3, np.inf, 1.5, 2.0, 0.1]], None, "pole_length = inf"),
           ("-inf", [[0.3, 0.5, -np.inf, 2.0, 0.1]], None, "T_min = -inf"),
           ("range", [[0.3, 8.4, 1.5, 2.0, 0.1]], None, "outside the problem's range"),
           ("duplicate", [GOOD_TAU, GOOD_TAU], [4, 4], "task id 4 appears 2 times"),
           ("negative id", [GOOD_TAU], [-3], "negative")]


@pytest.mark.parametrize("name, tau, ids, reason", CRAFTED, ids=[c[0] for c in CRAFTED])
def test_crafted_task_shards_are_refused_before_solving(tmp_path, name, tau, ids, reason):
    from storage import ShardError, validate_task_batch

    problem, meta, batch = _task_shard(tmp_path, tau, ids)
    with pytest.raises(ShardError, match=reason) as err:
        validate_task_batch(meta, batch, problem.task_space.low, problem.task_space.high, tmp_path / "t.parquet")
    assert "\n" not in str(err.value)
    problem, meta, batch = _task_shard(tmp_path, [GOOD_TAU])
    validate_task_batch(meta, batch, problem.task_space.low, problem.task_space.high)


def test_trajectory_outputs_are_written_as_a_pair(finished, tmp_path):
    from storage import ShardError, write_trajectory_outputs

    meta, batch = read_trajectory_shard(finished["run"] / "iter_000" / "trajectories" / "shard_00000.parquet")
    out = tmp_path / "out" / "shard_00000.parquet"
    write_trajectory_outputs(out, meta, batch)
    assert out.is_file() and out.with_suffix(".mcap").is_file()
    assert np.array_equal(read_trajectory_shard(out)[1].X, batch.X)
    dup = type(batch).concat([batch, batch])
    out2 = tmp_path / "out" / "shard_00001.parquet"
    with pytest.raises((ShardError, ValueError)):
        write_trajectory_outputs(out2, meta, dup)
    assert sorted(p.name for p in out.parent.iterdir()) == ["shard_00000.mcap", "shard_00000.parquet"]


# ----------------------------------------------- defect 5: worker kills within the resend budget
def killing_worker(task_shard, output, problem_config, warm_from_targets):
    """A stand-in for solve_shard that SIGKILLs its own process the first `kills[shard]` times."""
    from workers.solve_shard import ShardReport

    name = Path(task_shard).stem
    kills = problem_config["kills"].get(name, 0)
    marks = Path(problem_config["marks"])
    done = len(list(marks.glob(f"{name}.*")))
    if done < kills:
        (marks / f"{name}.{done}").touch()
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(0.05)
    return ShardReport(str(task_shard), str(output), 1, {"solved": 1}, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("kills, max_resends, failed", [
    ({"shard_00003": 1, "shard_00011": 1}, 2, []),  # two kills (the old budget: the whole batch failed)
    ({"shard_00003": 2, "shard_00007": 1, "shard_00015": 2}, 2, []),
    # beyond the budget: only that shard fails (a loss beside another shard is not charged: both are
    # resent alone, so 4 deaths exceed 2 resends however the first one fell)
    ({"shard_00005": 4}, 2, [5]),
    ({"shard_00005": 1}, 0, [5]),
])
def test_worker_kills_lose_only_running_shards(tmp_path, kills, max_resends, failed):
    from gtl_pipeline.config import ExecutionConfig
    from orchestrator.dispatch import DispatchError, ShardJob, dispatch_shards
    from orchestrator.executors import make_backend

    marks = tmp_path / "marks"
    marks.mkdir()
    jobs = [ShardJob(i, str(tmp_path / f"shard_{i:05d}.parquet"), str(tmp_path / f"out_{i:05d}.parquet"), 1)
            for i in range(20)]
    backend = make_backend(ExecutionConfig(executor="local", workers=2, max_resends=max_resends))
    landed = []
    cfg = {"kills": kills, "marks": str(marks)}
    if failed:
        with pytest.raises(DispatchError) as err:
            dispatch_shards(backend, jobs, cfg, lambda job, rep: landed.append(job.index), show_progress=False,
                            worker_fn=killing_worker)
        msg = str(err.value)
        # the shard killed past its budget fails; with no resends, so may the one running beside it (a
        # broken pool stops every worker: only shards that were running are lost, never queued ones)
        lost = sorted(set(range(20)) - set(landed))
        assert failed[0] in lost and len(lost) <= (2 if max_resends == 0 else 1), (lost, msg)
        assert msg.startswith(f"{len(lost)} of 20 shards failed") and len(msg) < 600, msg
        assert f"shard {failed[0]:05d}: worker lost" in msg and "max_resends" in msg
        failed = lost
    else:
        dispatch_shards(backend, jobs, cfg, lambda job, rep: landed.append(job.index), show_progress=False,
                        worker_fn=killing_worker)
    assert sorted(landed) == sorted(set(range(20)) - set(failed))  # 0 lost, 0 duplicated


# --------------------------------------------------------------------------- defect 9: timeouts
def test_timeout_clock_starts_when_the_worker_starts_the_shard(tmp_path):
    """A fresh spawned pool takes a while to start its workers; a limit shorter than that start-up
    but longer than the shards themselves times nothing out."""
    from gtl_pipeline.config import ExecutionConfig
    from orchestrator.dispatch import ShardJob, dispatch_shards
    from orchestrator.executors import make_backend

    marks = tmp_path / "marks"
    marks.mkdir()
    jobs = [ShardJob(i, str(tmp_path / f"shard_{i:05d}.parquet"), str(tmp_path / f"out_{i:05d}.parquet"), 1)
            for i in range(4)]
    backend = make_backend(ExecutionConfig(executor="local", workers=2))
    reps = dispatch_shards(backend, jobs, {"kills": {}, "marks": str(marks)}, None, show_progress=False,
                           shard_timeout_s=0.6, worker_fn=killing_worker)
    assert len(reps) == 4
    assert not list(tmp_path.glob(".*.started.tmp"))


def test_a_stored_timeout_too_small_says_how_to_change_it(tmp_path):
    cfg = _write_config(tmp_path / "cfg.yaml", _tiny(gtl={"n_tasks": 6, "shard_size": 6},
                                                     execution={"shard_timeout_s": 0.001, "workers": 1}))
    line = _refused(_gtl("iteration", "--config", cfg, "--run-dir", tmp_path / "R", "--no-progress"), "timed out")
    assert "--shard-timeout" in line
    _ok(_gtl("iteration", "--run-dir", tmp_path / "R", "--no-progress", "--shard-timeout", 0, timeout=600))


# ------------------------------------------- defect 1: outputs tied to their inputs and config
def test_an_output_whose_input_changed_is_recomputed_not_trained_on(finished, tmp_path):
    rd = _copy_run(finished, tmp_path)
    traj = rd.trajectories_dir(0) / "shard_00001.parquet"
    entry = rd.shard_entry(traj)
    assert entry["inputs"] == {"iter_000/tasks/shard_00001.parquet": sha256_file(rd.tasks_dir(0) / "shard_00001.parquet")}
    assert entry["config_sha256"]
    task = rd.tasks_dir(0) / "shard_00001.parquet"
    meta, batch = read_task_shard(task)
    batch.tau[0, 1] = 8.4e-6  # another task under the same name, recorded as if it were legitimate
    from storage import write_task_shard

    task.unlink()
    write_task_shard(task, meta, batch)
    rd.record_shard(0, "tasks", task, len(batch))
    assert not rd.shard_is_complete(0, "trajectories", traj)
    with pytest.raises(CorruptShardError, match="changed since"):
        rd.shards_of(0, "trajectories").verified()
    _refused(_gtl("train", "--run-dir", rd.root, "--iteration", 0), "changed since")


def test_worker_refuses_a_flipped_input_and_an_edited_config(finished, tmp_path):
    rd = _copy_run(finished, tmp_path)
    target = rd.targets_dir(0) / "shard_00001.parquet"
    out = rd.trajectories_dir(1) / "shard_00001.parquet"
    _flip(target, target.stat().st_size // 2)
    _refused(_gtl("worker", "solve-shard", target, "--out", out, "--record"), target.name, "checksum")
    assert not out.exists()
    _flip(target, target.stat().st_size // 2)  # back
    cfg = rd.root / "config.yaml"
    cfg.write_text(cfg.read_text().replace("intervals: 30", "intervals: 31"))
    _refused(_gtl("worker", "solve-shard", target, "--out", out, "--record"), "config.yaml", "differs")
    assert not out.exists()
    assert summarize(rd.root)["checksums"]["mismatched"] == ["config.yaml"]
