"""Bad configs fail before anything is written, naming the field."""
import subprocess
import sys

import pytest
import yaml

from gtl_pipeline.config import ConfigError, load_config, parse_config
from orchestrator.run import check_run_config
from tests.conftest import ROOT, TINY_SWINGUP


def _with(**changes):
    cfg = yaml.safe_load(yaml.safe_dump(TINY_SWINGUP))
    for dotted, value in changes.items():
        node = cfg
        *path, last = dotted.split(".")
        for p in path:
            node = node[p]
        node[last] = value
    return cfg


@pytest.mark.parametrize("change, field", [
    ({"gtl.n_tasks": -5}, "gtl.n_tasks"),
    ({"gtl.n_taks": 5}, "gtl.n_taks"),
    ({"problem.task_space.pole_mass": [0.5, 0.2]}, "problem.task_space.pole_mass"),
    ({"problem.task_space.pole_mas": [0.2, 0.3]}, "problem.task_space.pole_mas"),
    ({"problem.intervals": 1}, "problem.intervals"),
    ({"network.n_up": 0}, "network"),
    ({"training.lr": -1.0}, "training"),
    ({"execution.executor": "nonexistent"}, "execution.executor"),
    ({"execution.options": {"scheduler": "tcp://x:1"}}, "execution.options.scheduler"),  # not a local option
    ({"gtl.rho": -1.0}, "gtl.rho"),
    ({"gtl.method": "nonexistent"}, "gtl.method"),
    ({"gtl.alpha": 0.5}, "gtl.alpha"),  # GTL-0 has alpha = 0
])
def test_bad_values_name_the_field(change, field):
    """Parsing checks shapes and ranges; registry names (method, executor) are checked by the
    orchestrator, also before anything is written."""
    with pytest.raises(ConfigError) as exc:
        check_run_config(parse_config(_with(**change)))
    assert str(exc.value).startswith(field), str(exc.value)


def test_unknown_section_and_problem():
    with pytest.raises(ConfigError, match="^trainer: unknown section"):
        parse_config({**TINY_SWINGUP, "trainer": {}})
    with pytest.raises(ConfigError, match="^problem.name: unknown problem"):
        parse_config(_with(**{"problem.name": "pendulum"}))


def test_shipped_configs_parse():
    cfg = load_config(ROOT / "configs" / "swingup.yaml")
    assert cfg.gtl.n_tasks >= 1000 and cfg.problem["name"] == "swingup"
    assert cfg.make_problem().task_space.m == 5


@pytest.mark.parametrize("change", [{"gtl.n_tasks": -1}, {"problem.task_space.T_max": [2.5, 2.0]}, {"gtl.bogus": 1}])
def test_cli_rejects_bad_config_and_writes_nothing(tmp_path, change):
    cfg_path = tmp_path / "bad.yaml"
    cfg_path.write_text(yaml.safe_dump(_with(**change)))
    run_dir = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "orchestrator.cli", "iteration", "--config", str(cfg_path),
                           "--run-dir", str(run_dir), "--no-progress"], capture_output=True, text=True)
    assert proc.returncode != 0
    field = next(iter(change))
    assert field in proc.stderr, proc.stderr
    assert not run_dir.exists()
