"""`gtl report --map PX PY` and the sweep flags on a real tiny swing-up run: the map's solves stored
and reused, its counts against a recount from the stored arrays, the sweep moved by its flags, bad
options refused with one line."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml

from tests.conftest import TINY_SWINGUP

pytestmark = pytest.mark.slow

GRID = 3
PX, PY = "pole_mass", "initial_angle"


def _gtl(*args, ok=True):
    proc = subprocess.run([sys.executable, "-m", "orchestrator.cli", *map(str, args)], capture_output=True, text=True)
    if ok:
        assert proc.returncode == 0, proc.stderr
    return proc


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """Regression (iteration 0) and GTL-0 (iteration 1) of 12 tasks each, evaluated."""
    root = tmp_path_factory.mktemp("report_map")
    cfg = {k: dict(v) for k, v in TINY_SWINGUP.items()}
    cfg["gtl"].update(max_iterations=2)
    cfg["execution"] = {"executor": "serial"}
    path = root / "cfg.yaml"
    path.write_text(yaml.safe_dump(cfg))
    run = root / "run"
    _gtl("run", "--config", path, "--run-dir", run, "--iterations", 2, "--no-progress")
    _gtl("evaluate", "--run-dir", run, "--json", "--no-control")
    return run


def _stored(run, name):
    """The trajectories of one evaluation set, sorted by task id."""
    from orchestrator.sampling import SWEEP_ITERATION
    from storage import RunDir

    batch = RunDir(run).evaluation_shards(name, "trajectories", SWEEP_ITERATION).read_trajectories()
    return batch.select(np.argsort(batch.task_id))


def _space(run):
    """The run's task parameters in the problem's order, their declared ranges, and its state names."""
    from gtl_pipeline.config import load_config

    problem = load_config(run / "config.yaml").make_problem()
    ts = problem.task_space
    return list(ts.names), np.asarray(ts.low), np.asarray(ts.high), list(problem.state_names)


def _plain_recount(Q, ok, thr):
    """Adjacent pairs of cells with a value and those whose norm-inf difference exceeds thr."""
    pairs = above = 0
    for (i, j) in np.ndindex(ok.shape):
        for i2, j2 in ((i + 1, j), (i, j + 1)):
            if i2 < ok.shape[0] and j2 < ok.shape[1] and ok[i, j] and ok[i2, j2]:
                pairs += 1
                above += int(np.max(np.abs(Q[i2, j2] - Q[i, j])) > thr)
    return pairs, above


def test_map_is_stored_resumable_and_counted(run_dir, tmp_path):
    from gtl_pipeline.plotting.jumps import map_jumps
    from gtl_pipeline.training import load_checkpoint
    from storage import RunDir

    rd = RunDir(run_dir)
    out = tmp_path / "report"
    _gtl("report", run_dir, "--out", out, "--sweep", 5, "--map", PX, PY, "--map-grid", GRID, "--no-progress")
    assert (out / "fig_map2d.png").stat().st_size > 5000
    data = json.loads((out / "report.json").read_text())
    mp = data["map"]
    folder = mp["folder"]
    assert folder.startswith(f"map_{PX}_{PY}_{GRID}x{GRID}_")
    sets = rd.evaluation_sets(folder)
    assert f"{folder}_originals" in sets and any(s.startswith(f"{folder}_guided_gtl0_iter1_") for s in sets)
    md = (out / "report.md").read_text()
    assert f"## Map of jumps over {PX} x {PY}" in md and "![map](fig_map2d.png)" in md

    # the grid: PX along the rows, PY along the columns, the others at the centre of their range
    orig = _stored(run_dir, f"{folder}_originals")
    guided = _stored(run_dir, next(s for s in sets if "_guided_" in s))
    assert len(orig) == len(guided) == GRID * GRID
    names, low, high, states = _space(run_dir)
    ix, iy = names.index(PX), names.index(PY)
    np.testing.assert_allclose(orig.tau[:, ix], np.repeat(np.linspace(low[ix], high[ix], GRID), GRID))
    np.testing.assert_allclose(orig.tau[:, iy], np.tile(np.linspace(low[iy], high[iy], GRID), GRID))
    rest = [k for k in range(len(names)) if k not in (ix, iy)]
    np.testing.assert_allclose(orig.tau[:, rest], np.tile(0.5 * (low + high)[rest], (GRID * GRID, 1)))

    # the counts against a recount from the stored arrays (pole_theta: the metric channel)
    theta = states.index("pole_theta")
    thr = mp["threshold"]
    assert thr == TINY_SWINGUP["evaluation"]["thresholds"][0]
    net = load_checkpoint(rd.checkpoint(1))[0]
    Z = net.predict(orig.tau)[0]
    recount = {"original optima": (orig.X, orig.converged), "guided (gtl0_iter1)": (guided.X, guided.converged),
               "prediction gtl0_iter1": (Z, np.ones(len(Z), bool))}
    assert set(recount) <= set(mp["fields"]) and "prediction regression" in mp["fields"]
    for label, (X, ok) in recount.items():
        Q = np.asarray(X)[:, :, [theta]].reshape(GRID, GRID, X.shape[1], 1)
        ok = np.asarray(ok).reshape(GRID, GRID)
        got = mp["fields"][label]
        assert got["with_value"] == int(ok.sum()) and got["cells"] == GRID * GRID
        assert (got["pairs"], got["above_thr"]) == _plain_recount(Q, ok, thr), label
        mj = map_jumps(Q, ok, thr)
        assert got["jumps"] == [[*e[:4], *map(float, e[4:])] for e in mj["jumps"]], label
        assert got["unresolved"] == [[*e[:4], *map(float, e[4:])] for e in mj["unresolved"]], label
    # the swing direction flips at initial_angle 0: the optima's adjacent cells across it differ by far more
    assert mp["fields"]["original optima"]["above_thr"] >= 1
    assert f"| original optima | {mp['fields']['original optima']['with_value']}/{GRID * GRID} |" in md

    # a second report solves nothing new (the sweep's and the map's shards are reused)
    before = len(rd.shards())
    _gtl("report", run_dir, "--out", out, "--sweep", 5, "--map", PX, PY, "--map-grid", GRID, "--no-progress")
    assert len(RunDir(run_dir).shards()) == before
    assert json.loads((out / "report.json").read_text())["map"] == mp


def test_sweep_flags_move_the_sweep(run_dir, tmp_path):
    from storage import RunDir

    out = tmp_path / "report"
    _gtl("report", run_dir, "--out", out, "--sweep", 5, "--no-progress")
    default = json.loads((out / "report.json").read_text())["sweep"]
    assert default["parameter"] == "initial_angle" and default["range"] == [-0.5, 0.5] and default["at"] == {}
    assert default["channel"] == "pole_theta" and default["sample"] == round(0.2 * 199)
    _gtl("report", run_dir, "--out", out, "--sweep", 5, "--sweep-param", "pole_length", "--sweep-range", 0.5, 0.55,
         "--sweep-at", "initial_angle=0.3", "--sweep-at", "pole_mass=0.25", "--no-progress")
    moved = json.loads((out / "report.json").read_text())["sweep"]
    assert moved["parameter"] == "pole_length" and moved["range"] == [0.5, 0.55]
    assert moved["at"] == {"initial_angle": 0.3, "pole_mass": 0.25} and moved["folder"] != default["folder"]
    orig = _stored(run_dir, f"{moved['folder']}_originals")
    names, low, high, _ = _space(run_dir)
    col = {n: orig.tau[:, names.index(n)] for n in names}
    np.testing.assert_allclose(col["pole_length"], np.linspace(0.5, 0.55, 5))
    np.testing.assert_allclose(col["initial_angle"], 0.3)
    np.testing.assert_allclose(col["pole_mass"], 0.25)
    for n in ("T_min", "T_max"):  # the others at the centre
        np.testing.assert_allclose(col[n], 0.5 * (low + high)[names.index(n)])
    assert set(moved["counts"]) >= {"original optima", "guided (gtl0_iter1)", "prediction regression"}
    assert moved["counts"]["original optima"]["pairs"] == int(orig.converged.sum()) - 1
    # a given sweep draws the metric channel where the optima differ most
    assert moved["channel"] == "pole_theta" and 0 <= moved["sample"] < 200
    md = (out / "report.md").read_text()
    assert "The sweep pole_length in [0.5, 0.55] (initial_angle = 0.3, pole_mass = 0.25" in md
    assert (out / "fig_continuity.png").stat().st_size > 5000
    # the default sweep again: its folder reused, nothing solved
    before = len(RunDir(run_dir).shards())
    _gtl("report", run_dir, "--out", out, "--sweep", 5, "--no-progress")
    assert len(RunDir(run_dir).shards()) == before
    assert json.loads((out / "report.json").read_text())["sweep"]["folder"] == default["folder"]


@pytest.mark.parametrize("args, flag", [
    (["--map", PX, "pole_width"], "--map"),
    (["--map", PX, PX], "--map"),
    (["--map", PX, PY, "--map-grid", 1], "--map-grid"),
    (["--sweep-param", "pole_width"], "--sweep-param"),
    (["--sweep-range", -0.9, 0.3], "--sweep-range"),
    (["--sweep-param", "pole_mass", "--sweep-range", 0.3, 0.25], "--sweep-range"),
    (["--sweep-at", "pole_mass=0.9"], "--sweep-at"),
    (["--sweep-at", "pole_mass"], "--sweep-at"),
    (["--sweep-at", "initial_angle=0.1"], "--sweep-at"),  # the swept parameter itself
])
def test_bad_report_options_exit_2_with_one_line(run_dir, tmp_path, args, flag):
    from storage import RunDir

    before = len(RunDir(run_dir).shards())
    out = tmp_path / "never"
    proc = _gtl("report", run_dir, "--out", out, "--sweep", 5, *args, "--no-progress", ok=False)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"Error: {flag}:"), proc.stderr
    assert not out.exists() and len(RunDir(run_dir).shards()) == before


def test_a_default_sweep_solved_under_the_old_name_is_reused(run_dir):
    """Sweeps solved before the folder name said its tasks (evaluation/sweep_<parameter>_*) are
    reused when their tasks are the report's, and only then."""
    from orchestrator.evaluation import solve_set
    from orchestrator.report import _set_prefix, _sweep
    from orchestrator.run import open_run
    from orchestrator.sampling import SWEEP_ITERATION

    ctx = open_run(run_dir, show_progress=False, create=False)
    _, sweep = _sweep(ctx, "pole_mass", 4)
    solve_set(ctx, "sweep_pole_mass_originals", sweep, SWEEP_ITERATION)
    assert _set_prefix(ctx.rd, "sweep_pole_mass_4", sweep, legacy="sweep_pole_mass") == "sweep_pole_mass"
    _, other = _sweep(ctx, "pole_mass", 5)
    new = _set_prefix(ctx.rd, "sweep_pole_mass_5", other, legacy="sweep_pole_mass")
    assert new.startswith("sweep_pole_mass_5_") and new != _set_prefix(ctx.rd, "sweep_pole_mass_5", sweep)
