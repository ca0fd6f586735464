import os
from pathlib import Path

import pytest
import yaml

os.environ.setdefault("OMP_NUM_THREADS", "1")
# Compiled per-block code (problems/blocks.py): -O0 compiles the walking blocks in a third of -O1's time,
# and one cache for the whole session (the workers the tests spawn inherit both).
os.environ.setdefault("GTL_CODEGEN_FLAGS", "-O0")
os.environ.setdefault("GTL_CODEGEN_CACHE", str(Path(__file__).resolve().parent.parent / ".pytest_cache" / "codegen"))

from tests import point_mass_problem  # noqa: E402,F401 - registers the test-only problem (tests/point_mass_problem.py)

ROOT = Path(__file__).resolve().parent.parent

TINY_SWINGUP = {
    "problem": {
        "name": "swingup", "intervals": 30, "L_T": 200,  # 20 intervals: interpolated ODE residual above the validator's 5%
        "task_space": {"pole_mass": [0.2, 0.4], "pole_length": [0.45, 0.6], "T_min": [1.4, 1.7],
                       "T_max": [1.9, 2.3], "initial_angle": [-0.5, 0.5]},
    },
    "gtl": {"n_tasks": 12, "shard_size": 6, "rho": 1.0},
    "network": {"n_hidden_layers": 1, "hidden_size": 32, "n_up": 3, "kernel_size": 3},
    "training": {"epochs": 15, "batch_size": 8, "patience": 10, "num_threads": 1},
    "execution": {"executor": "process", "workers": 2},
    "evaluation": {"n_tasks": 6, "thresholds": [0.01, 0.1], "n_boot": 200},
}


@pytest.fixture
def tiny_config(tmp_path):
    """Write a tiny swing-up config; returns (path, dict) so tests can derive variants."""

    def make(**sections):
        cfg = {k: (dict(v) if isinstance(v, dict) else v) for k, v in TINY_SWINGUP.items()}
        for key, value in sections.items():
            cfg[key] = {**cfg.get(key, {}), **value}
        path = tmp_path / f"cfg_{len(list(tmp_path.glob('cfg_*.yaml')))}.yaml"
        path.write_text(yaml.safe_dump(cfg))
        return path, cfg

    return make
