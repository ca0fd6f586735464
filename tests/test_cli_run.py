"""One validated Run per command: the config parsed once, the problem built once, the executor
checked (and a Dask scheduler probed) once; `gtl submit --config` starts a new run for the plain
sbatch route; run-directory errors say what to do. No solve runs here: these are the fast checks."""
from __future__ import annotations

import dataclasses
import socket
import subprocess
import sys
import threading

import pytest
from click.testing import CliRunner

import gtl_pipeline.config as config_module
import gtl_pipeline.problems.registry as problem_registry
import orchestrator.executors.base as executor_base
from orchestrator.cli import main
from orchestrator.run import Run, open_run
from storage import RunDir


@pytest.fixture
def counted(monkeypatch):
    """Counts config parses (each parse checks its limits once), problem builds and backend checks."""
    n = {"parse": 0, "problem": 0, "backend": 0}

    def wrap(module, name, key):
        real = getattr(module, name)

        def counting(*args, **kwargs):
            n[key] += 1
            return real(*args, **kwargs)

        monkeypatch.setattr(module, name, counting)

    wrap(config_module, "_check_limits", "parse")
    wrap(problem_registry, "make_problem", "problem")
    wrap(executor_base, "check_execution", "backend")
    return n


def _cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def test_submit_creates_a_new_run_parsing_its_config_once(tmp_path, tiny_config, counted):
    cfg_path, cfg = tiny_config(execution={"executor": "serial"})
    run_dir = tmp_path / "new"
    res = _cli("submit", "--config", cfg_path, "--run-dir", run_dir, "--print-script")
    assert res.exit_code == 0, res.output
    assert counted == {"parse": 1, "problem": 1, "backend": 1}
    n_shards = cfg["gtl"]["n_tasks"] // cfg["gtl"]["shard_size"]
    assert f"#SBATCH --array=0-{n_shards - 1}" in res.output and "-m orchestrator.cli worker solve-shard" in res.output
    rd = RunDir(run_dir)
    assert rd.exists() and len(rd.shards_of(0, "tasks").recorded()) == n_shards
    # the same command again (the run exists now, no --config): the stored config, parsed once more
    again = _cli("submit", "--run-dir", run_dir)  # without --print-script: the script is written into the run
    assert again.exit_code == 0 and counted["parse"] == 2 and counted["backend"] == 2
    path = rd.job_script_path(0)
    assert path.is_file() and f"wrote {path}" in again.output and f"sbatch {path}" in again.output


def test_a_folder_that_is_not_a_run_says_how_to_create_one(tmp_path):
    for args in (("submit", "--run-dir", tmp_path / "empty", "--print-script"),
                 ("train", "--run-dir", tmp_path, "--iteration", 0)):
        res = CliRunner().invoke(main, [str(a) for a in args])
        assert res.exit_code == 2
        assert "create it with `gtl submit --config" in res.output and "gtl run --config" in res.output
        assert "create()" not in res.output
    assert not (tmp_path / "empty").exists()


def test_submit_refuses_a_bad_config_and_writes_nothing(tmp_path, tiny_config):
    cfg_path, _ = tiny_config(gtl={"method": "nope"})
    res = CliRunner().invoke(main, ["submit", "--config", str(cfg_path), "--run-dir", str(tmp_path / "r")])
    assert res.exit_code == 2 and "gtl.method: unknown method 'nope'" in res.output
    assert not (tmp_path / "r").exists()


def test_submit_on_a_locked_run_refuses(tmp_path, tiny_config):
    cfg_path, _ = tiny_config(execution={"executor": "serial"})
    run_dir = tmp_path / "r"
    assert _cli("submit", "--config", cfg_path, "--run-dir", run_dir, "--print-script").exit_code == 0
    with RunDir(run_dir).exclusive():  # another command holds the run
        proc = subprocess.run([sys.executable, "-m", "orchestrator.cli", "submit", "--run-dir", str(run_dir),
                               "--print-script"], capture_output=True, text=True)
    assert proc.returncode == 2 and "lock" in proc.stderr.lower(), proc.stderr


def test_execution_overrides_give_a_new_run_not_a_reparse(tmp_path, tiny_config, counted):
    cfg_path, _ = tiny_config()
    run = open_run(tmp_path / "r", cfg_path, show_progress=False)
    assert counted["parse"] == 1 and counted["problem"] == 1
    other = run.with_execution({"executor": "serial", "workers": 1})
    assert isinstance(other, Run) and other is not run
    assert other.cfg.execution.executor == "serial" and run.cfg.execution.executor == "process"
    assert other.problem is run.problem and other.method is run.method
    assert counted["parse"] == 1 and counted["problem"] == 1 and counted["backend"] == 2
    with pytest.raises(dataclasses.FrozenInstanceError):
        run.cfg = other.cfg


def test_the_dask_scheduler_is_probed_once_per_command(tmp_path, tiny_config, monkeypatch):
    import orchestrator.executors.dask as dask_backend

    probes = []
    real = dask_backend._probe
    monkeypatch.setattr(dask_backend, "_probe", lambda *a, **k: (probes.append(a), real(*a, **k))[1])
    server = socket.create_server(("127.0.0.1", 0))  # something listening where the scheduler would be
    port = server.getsockname()[1]
    threading.Thread(target=lambda: [server.accept()[0].close() for _ in range(3)], daemon=True).start()
    cfg_path, _ = tiny_config(execution={"executor": "dask", "options": {"scheduler": f"tcp://127.0.0.1:{port}"}})
    try:
        res = _cli("submit", "--config", cfg_path, "--run-dir", tmp_path / "r", "--print-script")
    finally:
        server.close()
    assert res.exit_code == 0, res.output
    assert len(probes) == 1


def test_a_plugin_method_installs_as_an_entry_point(tmp_path, monkeypatch):
    """The registry helper's entry-point group, with a real installed distribution's metadata."""
    from orchestrator.methods import METHODS, method_class
    from orchestrator.methods.regression import Regression

    dist = tmp_path / "gtl_plugin_demo-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: gtl-plugin-demo\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[gtl_pipeline.methods]\n"
                                           "plugin_regression = orchestrator.methods.regression:Regression\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "plugin_regression" in METHODS.names()
    assert method_class("plugin_regression") is Regression
