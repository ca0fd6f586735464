"""`gtl report` on a small swing-up run: figures, the Table II analogue, several seeds, reuse of solves."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.slow


def _gtl(*args):
    proc = subprocess.run([sys.executable, "-m", "orchestrator.cli", *map(str, args)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    return proc


def test_report_of_two_seeds(tmp_path, tiny_config):
    runs = []
    for seed in (0, 1):
        cfg_path, _ = tiny_config(gtl={"seed": seed, "max_iterations": 2}, training={"seed": seed},
                                  execution={"executor": "serial"})
        run_dir = tmp_path / f"run{seed}"
        _gtl("run", "--config", cfg_path, "--run-dir", run_dir, "--iterations", 2, "--no-progress")
        _gtl("evaluate", "--run-dir", run_dir, "--json", "--no-control")
        runs.append(run_dir)
    out = tmp_path / "report"
    _gtl("report", *runs, "--out", out, "--sweep", 7, "--no-progress")
    for name in ("fig_trajectories.png", "fig_continuity.png", "fig_errors.png", "fig_training.png"):
        assert (out / name).stat().st_size > 5000, name
    md = (out / "report.md").read_text()
    assert "Table II analogue" in md and "> 0.015" in md and "gtl0_iter1" in md and "± " in md
    data = json.loads((out / "report.json").read_text())
    rows = {(r["model"], r["vs"]): r for r in data["table"]}
    assert rows[("regression", "original")]["runs"] == 2
    # the controls of "vs guided" (last model only) and failed solves counted in their own column
    assert rows[("gtl0_iter1", "rho0_warm")]["runs"] == rows[("gtl0_iter1", "guided_cold")]["runs"] == 2
    assert ("regression", "rho0_warm") not in rows and all("failed" in r for r in data["table"])
    assert "control: rho 0 from the prediction" in md and "control: rho from the cold guess" in md
    # feasibility: every validator level, raw and after the repair (evaluation.repair_iterations = 5)
    assert "## Feasibility" in md and "failing checks (raw)" in md and "<= 5 iterations" in md
    for level in ("executable", "dynamic"):
        assert f"raw: {level}" in md and f"repaired: {level}" in md
    feas = {r["model"]: r for r in data["feasibility"]}
    assert set(feas) >= {"regression", "gtl0_iter1"}
    for m in ("regression", "gtl0_iter1"):
        assert feas[m]["runs"] == feas[m]["repair_runs"] == 2 and feas[m]["repair_budget"] == [5]
        assert set(feas[m]["raw"]) == set(feas[m]["repaired"]) == {"executable", "dynamic"}
        assert 0 <= feas[m]["converged"][0] <= 1 and feas[m]["iterations_median"][0] <= 5
        assert sum(feas[m]["raw_failed_checks"].values()) >= 1  # the tiny networks' predictions fail checks
    assert set(data["jumps"]) >= {"original optima", "prediction regression", "prediction gtl0_iter1"}
    # the last model against the others with an interval over both seeds (a two-level bootstrap)
    assert "## Comparisons across seeds" in md
    cmp = {(r["b"], r["vs"], r["statistic"]): r for r in data["seed_comparisons"]}
    assert {("regression", "original", "median"), ("regression", "guided", "mean")} <= set(cmp)
    for r in cmp.values():
        assert r["n_runs"] == 2 and r["low"] <= r["high"] and len(r["per_run"]) == 2
        assert np.isclose(r["diff"], np.mean(r["per_run"]))
    # the sweep's solves are stored once: a second report solves nothing new
    from storage import RunDir

    before = len(RunDir(runs[0]).shards())
    _gtl("report", runs[0], "--out", out, "--sweep", 7, "--no-progress")
    assert len(RunDir(runs[0]).shards()) == before
    # no sweep (experiments.py --sweep 0): the report without the continuity figure, and no solves
    from orchestrator.report import write_report

    out0 = tmp_path / "report_no_sweep"
    md0 = write_report([runs[0]], out0, n_sweep=0, show_progress=False).read_text()
    assert "No continuity sweep" in md0 and "## Feasibility" in md0 and not (out0 / "fig_continuity.png").exists()
    assert json.loads((out0 / "report.json").read_text())["sweep"] is None
    assert len(RunDir(runs[0]).shards()) == before


def test_jump_count_separates_jumps_from_slopes():
    import numpy as np

    from gtl_pipeline.plotting.report_figures import count_jumps

    x = np.linspace(0, 1, 101)
    assert count_jumps(3 * x, 0.01) == 0  # steep but continuous: every step is 0.03 > 0.01
    assert count_jumps(np.where(x < 0.5, x, x + 1.0), 0.01) == 1
    assert count_jumps(np.r_[np.where(x < 0.5, x, x + 1.0), np.nan], 0.01) == 1  # failed solves skipped


def test_seed_comparisons_skip_references_a_model_has_no_value_for():
    """Baselines carry vs-guided arrays with no finite value (they have no guided solves), and their
    chosen k differs between seeds (baseline_knn_k8 / _k3): the comparison across seeds matches them
    by family and leaves out a reference without a common finite task, instead of failing."""
    import numpy as np

    from orchestrator.report import _seed_comparisons

    rng = np.random.default_rng(0)
    runs = []
    for k in (8, 3, 13):
        errors = {}
        for model in ("regression", "gtl0_iter1", f"baseline_knn_k{k}", "baseline_poly1"):
            errors[f"{model}__vs_original"] = rng.uniform(0.1, 0.5, 20)
            errors[f"{model}__vs_guided"] = (rng.uniform(0.05, 0.2, 20) if not model.startswith("baseline")
                                             else np.full(20, np.nan))
        rows = [{"model": m, "vs": "original"} for m in ("regression", "gtl0_iter1", f"baseline_knn_k{k}",
                                                          "baseline_poly1")]
        runs.append(({"rows": rows}, errors))
    out = _seed_comparisons(runs, "gtl0_iter1")
    got = {(r["b"], r["vs"]) for r in out}
    assert got == {("regression", "original"), ("regression", "guided"), ("baseline_knn_k8", "original"),
                   ("baseline_poly1", "original")}
    assert all(len(r["per_run"]) == 3 for r in out)
