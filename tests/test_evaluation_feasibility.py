"""Feasibility as a metric (raw and repaired, per validator level), failed guided solves counted as
failures, and the two controls of "vs guided" (orchestrator/evaluation.py), on a tiny point-mass run."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import yaml

from gtl_pipeline.metrics import norm_inf_error
from orchestrator.evaluation import evaluate_run, format_evaluation, summarize_with_failures

CONFIG = {
    "problem": {"name": "point_mass", "knots": 6, "L_T": 61},  # 61 samples: its optima pass the validator
    "gtl": {"n_tasks": 4, "shard_size": 4, "rho": 1.0, "max_iterations": 2},
    "network": {"n_hidden_layers": 1, "hidden_size": 16, "n_up": 2, "kernel_size": 3},
    "training": {"epochs": 3, "batch_size": 4, "patience": 3, "num_threads": 1},
    "execution": {"executor": "serial"},  # in-process: the failure test patches the solver
    "evaluation": {"n_tasks": 4, "n_boot": 100, "thresholds": [0.01]},
}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from orchestrator.iteration import run_iteration

    root = tmp_path_factory.mktemp("feas")
    cfg = root / "cfg.yaml"
    cfg.write_text(yaml.safe_dump(CONFIG))
    run_iteration(root / "run", cfg, show_progress=False)
    run_iteration(root / "run", show_progress=False)
    return root / "run"


def _trajectories(run_dir, prefix: str):
    from orchestrator.evaluation import EV
    from storage import RunDir, read_trajectory_shard

    rd = RunDir(run_dir)
    [folder] = [d for d in rd.evaluation_dir().iterdir() if d.name.startswith(prefix)]
    shards = rd.evaluation_shards(folder.name, "trajectories", EV)
    batch = shards.read_trajectories()
    return read_trajectory_shard(shards.recorded()[0])[0], batch.select(np.argsort(batch.task_id))


def test_failures_are_counted_not_dropped():
    e = np.array([0.001, 0.02, math.inf, np.nan])  # NaN: no reference (failed original), left out
    s = summarize_with_failures(e, (0.01,))
    assert (s["n"], s["failed"]) == (3, 1)
    assert s["mean"] == math.inf and s["mean_solved"] == pytest.approx(0.0105)
    assert s["frac_above_0.01"] == pytest.approx(2 / 3) and s["median"] == pytest.approx(0.02)
    assert s["p95"] == math.inf and s["max"] == math.inf
    clean = summarize_with_failures(np.array([0.001, 0.02, 0.03]), (0.01,))  # no failure: summarize_errors
    assert clean["failed"] == 0 and clean["p95"] == pytest.approx(np.percentile([0.001, 0.02, 0.03], 95))


@pytest.mark.slow  # a training or a solve set: the full suite, not the fast lane (make test-fast)
def test_repair_budget_and_controls(run_dir):
    zero = evaluate_run(run_dir, control=False, show_progress=False, repair_iterations=0)
    assert zero["repair_iterations"] == 0 and zero["repaired_feasibility"] == {}
    assert not any("repaired_executable" in r for r in zero["rows"])
    one = evaluate_run(run_dir, control=False, show_progress=False, repair_iterations=1)
    many = evaluate_run(run_dir, control=False, show_progress=False, repair_iterations=40)
    json.dumps(many)
    models = ["regression", "gtl0_iter1"]
    assert set(many["repaired_feasibility"]) == set(models)  # trained models only, no baselines
    for m in models:
        raw, r1, r40 = (many["prediction_feasibility"][m], one["repaired_feasibility"][m],
                        many["repaired_feasibility"][m])
        assert set(r40["levels"]) == set(raw["levels"]) == {"executable"}  # every level the validator has
        # one iteration moves the prediction but does not converge; forty converge to feasible optima
        assert r1["budget"] == 1 and r1["iterations_median"] <= 1 and r1["converged_fraction"] < 1
        assert r40["converged_fraction"] == 1.0 and r40["levels"]["executable"] == 1.0 and not r40["failed_checks"]
        assert r40["levels"]["executable"] >= r1["levels"]["executable"] >= 0
        assert r40["moved_median"] > 0 and r40["iterations_median"] > 1
        row = next(r for r in many["rows"] if r["model"] == m and r["vs"] == "original")
        assert row["repaired_executable"] == 1.0 and row["repair_converged"] == 1.0
        assert row["prediction_executable"] == raw["levels"]["executable"]
    # the repair solves: the original NLP (rho 0) from the prediction, their own folder per budget
    meta, rep = _trajectories(run_dir, "repair1_gtl0_iter1_")
    assert meta.repair_iterations == 1 and meta.rho == 0.0 and set(rep.start) == {"repair"}
    assert np.all(np.isnan(rep.guide_distance)) and set(rep.iterations.tolist()) <= {0, 1}

    # the two controls of "vs guided": last model only, each from its own solves
    ctrl = {(c["model"], c["vs"]): c for c in many["guided_controls"]}
    assert set(ctrl) == {("gtl0_iter1", "rho0_warm"), ("gtl0_iter1", "guided_cold")}
    errors = np.load(run_dir / "evaluation" / "errors.npz")
    from gtl_pipeline.training import load_checkpoint
    from storage import RunDir

    tau = _trajectories(run_dir, "originals")[1].tau
    Z_X, _ = load_checkpoint(RunDir(run_dir).checkpoint(1))[0].predict(tau)
    meta_w, warm = _trajectories(run_dir, "control_rho0_warm_gtl0_iter1_")
    meta_c, cold = _trajectories(run_dir, "control_guided_cold_gtl0_iter1_")
    _, guided = _trajectories(run_dir, "guided_gtl0_iter1_")
    assert meta_w.rho == 0.0 and meta_w.repair_iterations == -1 and set(warm.start) == {"warm"}
    assert meta_c.rho == CONFIG["gtl"]["rho"] and set(cold.start) == {"cold"}
    assert set(guided.start) <= {"warm", "cold_fallback"} and "warm" in set(guided.start)
    assert np.all(np.isnan(warm.guide_distance)) and np.all(np.isfinite(cold.guide_distance))
    ch = [0]  # the point mass's metric channel x
    for ref, sols in (("rho0_warm", warm), ("guided_cold", cold)):
        expect = np.where(sols.outcome != "failed", norm_inf_error(Z_X, sols.X, ch), np.inf)
        np.testing.assert_allclose(errors[f"gtl0_iter1__vs_{ref}"], expect)
        assert ctrl[("gtl0_iter1", ref)]["n"] == CONFIG["evaluation"]["n_tasks"]
        assert ctrl[("gtl0_iter1", ref)]["median"] == pytest.approx(np.median(expect))
    assert "regression__vs_rho0_warm" not in errors.files
    text = format_evaluation(many)
    head = text.splitlines()[3]  # the headline table's header: vs original, raw then repaired feasibility
    assert head.index("vs original: median") < head.index("raw executable") < head.index("repaired executable")
    assert "rho0_warm" in text and "guided_cold" in text and "failing checks by count" in text


@pytest.mark.slow  # a training or a solve set: the full suite, not the fast lane (make test-fast)
def test_failed_guided_solve_is_a_failure(run_dir, monkeypatch):
    """A guided solve that fails is an error of +inf in its row (n unchanged, counted in `failed`)."""
    from gtl_pipeline.problems.solver import ProblemSolver
    from orchestrator.sampling import VALIDATION_ITERATION, central, sample_tasks
    from orchestrator.run import open_run

    ctx = open_run(run_dir, show_progress=False)
    ev = ctx.cfg.evaluation
    _, tau = sample_tasks(central(ctx.problem.task_space, ev.central_fraction), ev.n_tasks, ev.validation_seed,
                          VALIDATION_ITERATION)[:2]
    doomed = tau[1]
    original = ProblemSolver.solve_task

    def solve_task(self, tau, Z_X=None, Z_T=None, lam_X=None, lam_T=None, rho=0.0, gamma=1.0,
                   warm_from_targets=True, iterate=None):
        if rho > 0 and warm_from_targets and np.allclose(tau, doomed):  # the guided solve of one task
            return self._failed("forced failure (test)", "warm", 0.0, 0.0)
        return original(self, tau, Z_X, Z_T, lam_X, lam_T, rho, gamma, warm_from_targets, iterate)

    monkeypatch.setattr(ProblemSolver, "solve_task", solve_task)
    res = evaluate_run(run_dir, control=False, show_progress=False, split="validation", repair_iterations=0)
    n = CONFIG["evaluation"]["n_tasks"]
    for m in ("regression", "gtl0_iter1"):
        g = next(r for r in res["rows"] if r["model"] == m and r["vs"] == "guided")
        assert (g["n"], g["failed"], g["guided_failed"]) == (n, 1, 1)
        assert g["mean"] == math.inf and math.isfinite(g["mean_solved"]) and g["frac_above_0.01"] >= 1 / n
        o = next(r for r in res["rows"] if r["model"] == m and r["vs"] == "original")
        assert o["failed"] == 0 and o["n"] == n  # the originals solved: vs original is untouched
    errors = np.load(run_dir / "evaluation" / "validation_errors.npz")
    e = errors["gtl0_iter1__vs_guided"]
    assert np.isinf(e[1]) and np.isfinite(np.delete(e, 1)).all()
    # the cold control is not a guided solve from Z: not forced to fail
    assert next(c for c in res["guided_controls"] if c["vs"] == "guided_cold")["failed"] == 0
    comp = [c for c in res["comparisons"] if c["errors"] == "vs_guided"]
    assert comp and all(c["n"] == n - 1 and c["n_failed_left_out"] == 1 for c in comp)
    assert " inf" in format_evaluation(res)
