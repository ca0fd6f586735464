"""Full GTL (ADMM): the multiplier update, how Lambda enters a solve, the stopping rule, end to end."""
from __future__ import annotations

import numpy as np
import pytest
import yaml

from gtl_pipeline.problems.registry import get_bundle
from orchestrator.methods.gtl import multiplier_update

pytestmark = pytest.mark.slow


def test_multiplier_update_formula_and_failed_tasks_keep_theirs():
    rng = np.random.default_rng(0)
    lam_X, X, Z_X = (rng.normal(size=(3, 4, 2)) for _ in range(3))
    lam_T, T, Z_T = (rng.normal(size=3) for _ in range(3))
    ok = np.array([True, False, True])
    new_X, new_T = multiplier_update(lam_X, lam_T, X, T, Z_X, Z_T, alpha=0.5, gamma=2.0, ok=ok)
    np.testing.assert_allclose(new_X[ok], lam_X[ok] + 0.5 * (X[ok] - Z_X[ok]))
    np.testing.assert_allclose(new_T[ok], lam_T[ok] + 0.5 * 2.0 * (T[ok] - Z_T[ok]))
    np.testing.assert_array_equal(new_X[1], lam_X[1])
    assert new_T[1] == lam_T[1]


def test_lambda_shifts_the_guided_solve_as_the_formula_says():
    """D depends on X - Z + Lambda only: solving with (Z, Lambda) is solving with (Z - Lambda, 0); with a
    strong pull the solution moves to Z - Lambda (a feasible target) instead of Z."""
    problem = get_bundle("point_mass").make_problem({"name": "point_mass", "knots": 8})
    solver = problem.build()
    tau = np.array([1.0, 1.0, 2.0])
    ref = solver.solve(tau)
    # a feasible trajectory of this task (the optimum of a faster move), as the target Z - Lambda
    target = solver.solve(np.array([1.0, 1.0, 1.0]))
    lam_X = 0.3 * np.ones_like(ref.X)
    lam_T = 0.05
    Z_X, Z_T = target.X + lam_X, target.T + lam_T
    with_lam = solver.solve(tau, Z_X=Z_X, Z_T=Z_T, lam_X=lam_X, lam_T=lam_T, rho=100.0)
    shifted = solver.solve(tau, Z_X=Z_X - lam_X, Z_T=Z_T - lam_T, rho=100.0)
    np.testing.assert_allclose(with_lam.X, shifted.X, atol=1e-6)
    assert with_lam.T == pytest.approx(shifted.T, abs=1e-6)
    # Lambda moved the solution: away from the unshifted target Z, towards Z - Lambda
    plain = solver.solve(tau, Z_X=Z_X, Z_T=Z_T, rho=100.0)
    d = lambda a, b: float(np.abs(a - b).max())  # noqa: E731
    assert d(with_lam.X, target.X) < 0.02 and abs(with_lam.T - target.T) < 0.02
    assert d(plain.X, target.X) > 0.1 and d(ref.X, target.X) > 0.1


def _run_gtl(tmp_path, **gtl):
    from orchestrator.iteration import run

    cfg = {"problem": {"name": "point_mass", "knots": 6},
           "gtl": {"method": "gtl", "n_tasks": 6, "shard_size": 3, "rho": 2.0, "alpha": 1.0, "max_iterations": 3,
                   **gtl},
           "network": {"n_hidden_layers": 1, "hidden_size": 16, "n_up": 2, "kernel_size": 3},
           "training": {"epochs": 20, "batch_size": 4, "patience": 20, "num_threads": 1},
           "execution": {"executor": "serial"}, "evaluation": {"n_tasks": 2, "n_boot": 100}}
    path = tmp_path / "gtl.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return run(tmp_path / "run", path, iterations=5, show_progress=False)


def test_full_gtl_end_to_end(tmp_path):
    from gtl_pipeline.training import load_checkpoint
    from storage import RunDir

    summaries = _run_gtl(tmp_path, admm_tol=0.0)
    rd = RunDir(tmp_path / "run")
    assert [s["label"] for s in summaries][:2] == ["regression", "gtl_iter1"]
    y0 = rd.shards_of(0, "trajectories").read_trajectories()
    y1 = rd.shards_of(1, "trajectories").read_trajectories()
    # a fixed task set: the same tasks every iteration
    np.testing.assert_array_equal(np.sort(y0.task_id), np.sort(y1.task_id))
    # iteration 1 carries Lambda^0 = alpha (Y^0 - W^0(tau)) and the targets Z^0 = W^0(tau)
    o0, o1 = np.argsort(y0.task_id), np.argsort(y1.task_id)
    Z_X, Z_T = load_checkpoint(rd.checkpoint(0))[0].predict(y0.tau[o0])
    np.testing.assert_allclose(y1.Z_X[o1], Z_X, atol=1e-9)
    np.testing.assert_allclose(y1.lam_X[o1], 1.0 * (y0.X[o0] - Z_X), atol=1e-9)
    np.testing.assert_allclose(y1.lam_T[o1], 1.0 * (y0.T[o0] - Z_T), atol=1e-9)
    assert np.abs(y1.lam_X).max() > 1e-4  # the multipliers are not trivially zero
    # every iteration after 0 records the ADMM residuals; the run stopped by its rule or the budget
    assert all("primal_residual_mean" in s for s in summaries[1:])
    assert summaries[-1]["stop"] and len(summaries) <= 3
    # held-out evaluation: guided solves with Lambda = 0, and an equal-data Regression control
    from orchestrator.evaluation import evaluate_run

    result = evaluate_run(tmp_path / "run", show_progress=False)
    last = summaries[-1]["iteration"]
    n_solved = 6 * (last + 1)
    models = {r["model"] for r in result["rows"]}
    assert {m for m in models if not m.startswith("baseline_")} == {
        "regression", *(f"gtl_iter{k}" for k in range(1, last + 1)), f"regression_control_{n_solved}tasks"}


def test_full_gtl_stops_when_the_multipliers_settle(tmp_path):
    summaries = _run_gtl(tmp_path, admm_tol=1e9, max_iterations=10)
    assert len(summaries) == 2 and summaries[-1]["stop"]  # iteration 1's change is below the huge tolerance


def test_full_gtl_refuses_alpha_zero(tmp_path):
    from gtl_pipeline.checks import ConfigError

    with pytest.raises(ConfigError, match="^gtl.alpha"):
        _run_gtl(tmp_path, alpha=0.0)
    assert not (tmp_path / "run").exists()
