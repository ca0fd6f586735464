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
    # iteration 1 carries the paper's Lambda^0 = 0 and the targets Z^0 = W^0(tau)
    o0, o1 = np.argsort(y0.task_id), np.argsort(y1.task_id)
    Z_X, Z_T = load_checkpoint(rd.checkpoint(0))[0].predict(y0.tau[o0])
    np.testing.assert_allclose(y1.Z_X[o1], Z_X, atol=1e-9)
    assert y1.lam_X is not None and not np.any(y1.lam_X) and not np.any(y1.lam_T)
    # the first update follows iteration 1: Lambda^1 = alpha ((X^1, gamma T^1) - Z^1), what iteration 2 carries
    from orchestrator.methods.gtl import GTL
    from orchestrator.run import open_run

    ctx = open_run(tmp_path / "run", show_progress=False)
    method = GTL(ctx.cfg)
    s1 = method._state(ctx, 1)
    Z1_X, Z1_T = load_checkpoint(rd.checkpoint(1))[0].predict(y1.tau[o1])
    ok = y1.outcome[o1] != "failed"
    np.testing.assert_allclose(s1["lam_X"][ok], 1.0 * (y1.X[o1][ok] - Z1_X[ok]), atol=1e-9)
    np.testing.assert_allclose(s1["lam_T"][ok], 1.0 * (y1.T[o1][ok] - Z1_T[ok]), atol=1e-9)
    assert np.abs(s1["lam_X"]).max() > 1e-4  # the multipliers are not trivially zero
    # residuals: primal (and its square, the paper's stopping quantity), dual rho ||Z^1 - Z^0||
    ch = ctx.bundle.error_indices(ctx.problem)
    r1 = np.abs(y1.X[o1] - Z1_X)[:, :, ch].max(axis=(1, 2))[ok]
    assert s1["primal_residual_mean"] == pytest.approx(r1.mean()) and s1["primal_residual_sq_mean"] == pytest.approx(
        (r1**2).mean())
    assert s1["dual_residual_mean"] == pytest.approx(2.0 * np.abs(Z1_X - Z_X)[:, :, ch].max(axis=(1, 2)).mean())
    assert method._state(ctx, 0)["dual_residual_mean"] is None and method._state(ctx, 0)["multiplier_change_mean"] == 0
    if len(summaries) > 2:
        y2 = rd.shards_of(2, "trajectories").read_trajectories()
        np.testing.assert_allclose(y2.lam_X[np.argsort(y2.task_id)], s1["lam_X"], atol=1e-9)
    # the separate validation set for model selection: original optima of the validation tasks,
    # solved where `gtl evaluate --split validation` finds them
    from orchestrator.sampling import VALIDATION_ITERATION

    tau_v, X_v, T_v = method.validation_set(ctx)
    assert tau_v.shape == (2, 3) and X_v.shape[0] == T_v.shape[0] == 2
    assert rd.evaluation_shards("validation_originals", "trajectories", VALIDATION_ITERATION).recorded()
    assert not set(map(tuple, tau_v)) & set(map(tuple, y0.tau))
    # iteration 1 re-solves each task from its iteration-0 primal-dual iterate (kept beside the shard)
    from storage.iterates import iterate_path, read_iterates

    assert set(y1.start) <= {"warm_iterate", "warm", "cold_fallback"} and (y1.start == "warm_iterate").mean() >= 0.5
    kept = [read_iterates(iterate_path(p)) for p in rd.shards_of(0, "trajectories").recorded()]
    assert all(k is not None for k in kept) and sum(len(k["task_id"]) for k in kept) == 6
    last_it = summaries[-1]["iteration"]
    assert not any(iterate_path(p).exists() for p in rd.shards_of(last_it, "trajectories").recorded())
    # every iteration records the ADMM residuals; the run stopped by its rule or the budget
    assert all({"primal_residual_mean", "primal_residual_sq_mean", "dual_residual_mean"} <= set(s) for s in summaries)
    assert summaries[-1]["stop"] and len(summaries) <= 3
    assert summaries[-1]["stop_rule"] in ("primal_residual_sq_not_decreasing", "max_iterations")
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
    assert summaries[-1]["stop_rule"] == "multiplier_change_below_admm_tol" and summaries[0]["stop_rule"] is None


@pytest.mark.parametrize("alpha", [1.5, 10.0])
def test_alpha_above_one_is_refused_when_the_config_is_parsed(alpha):
    from gtl_pipeline.checks import ConfigError
    from gtl_pipeline.config import GTLConfig, parse_config

    raw = {"problem": {"name": "point_mass", "knots": 6}, "gtl": {"method": "gtl", "alpha": alpha}}
    with pytest.raises(ConfigError, match=r"^gtl\.alpha: must be at most 1.*paper.*over-relaxes"):
        parse_config(raw)
    assert GTLConfig(method="gtl", alpha=1.0).alpha == 1.0  # the paper's ADMM step is allowed


def test_full_gtl_refuses_alpha_zero(tmp_path):
    from gtl_pipeline.checks import ConfigError

    with pytest.raises(ConfigError, match="^gtl.alpha"):
        _run_gtl(tmp_path, alpha=0.0)
    assert not (tmp_path / "run").exists()


def test_iterate_warm_start_saves_solver_iterations(tmp_path):
    """Re-solving full GTL's fixed tasks from their previous primal-dual point takes fewer Ipopt
    iterations than starting from the prediction Z (the same guided problems: same W^0, Lambda^0)."""
    from storage import RunDir

    its = {}
    for flag in (True, False):
        (tmp_path / str(flag)).mkdir()
        _run_gtl(tmp_path / str(flag), admm_tol=0.0, max_iterations=2, warm_start_from_iterates=flag)
        y1 = RunDir(tmp_path / str(flag) / "run").shards_of(1, "trajectories").read_trajectories()
        its[flag] = y1
    o = [np.argsort(its[f].task_id) for f in (True, False)]
    np.testing.assert_allclose(its[True].Z_X[o[0]], its[False].Z_X[o[1]])  # the same guided problems
    np.testing.assert_allclose(its[True].X[o[0]], its[False].X[o[1]], atol=1e-4)  # the same optima
    assert set(its[False].start) <= {"warm", "cold_fallback"}
    assert np.mean(its[True].iterations) < np.mean(its[False].iterations)


def test_iterates_round_trip_and_a_bad_file_is_no_hint(tmp_path):
    from storage import ShardMeta, TaskBatch, read_task_shard, write_task_shard
    from storage.iterates import read_iterates, write_iterates

    rng = np.random.default_rng(1)
    w, g = rng.normal(size=(3, 7)), rng.normal(size=(3, 5))
    path = write_iterates(tmp_path / "a.iterate.npz", [4, 5, 6], w, g, -w)
    back = read_iterates(path)
    np.testing.assert_array_equal(back["w"], w)
    np.testing.assert_array_equal(back["lam_g"], g)
    path.write_bytes(path.read_bytes()[:50])  # truncated
    assert read_iterates(path) is None
    assert read_iterates(tmp_path / "missing.iterate.npz") is None
    with pytest.raises(ValueError, match="lam_x"):
        write_iterates(tmp_path / "b.iterate.npz", [1], w[:1], g[:1], w[:1, :3])
    # task shards carry the iterate as warm-start columns (all three or none)
    meta = ShardMeta(problem="p", param_names=["a"], param_units=["m"], state_names=["x", "v"], control_names=["u"],
                     L_T=4, iteration=1, rho=1.0, keep_iterates=True)
    Z = rng.normal(size=(3, 4, 2))
    batch = TaskBatch(task_id=[4, 5, 6], iteration=1, tau=rng.normal(size=(3, 1)), Z_X=Z, Z_T=np.ones(3),
                      warm_w=w, warm_lam_g=g, warm_lam_x=-w)
    m2, b2 = read_task_shard(write_task_shard(tmp_path / "t.parquet", meta, batch))
    assert m2.keep_iterates
    np.testing.assert_array_equal(b2.warm_lam_g, g)
    np.testing.assert_array_equal(b2.warm_lam_x, -w)
    with pytest.raises(ValueError, match="all or none"):
        TaskBatch(task_id=[4, 5, 6], iteration=1, tau=rng.normal(size=(3, 1)), warm_w=w)


def test_evaluation_adopts_the_originals_of_a_run_with_the_same_tasks(tmp_path):
    """A second run with the same problem and test split copies the held-out optima (verified, the
    same checksums) instead of re-solving them; a different split is refused before anything is copied."""
    from orchestrator.evaluation import evaluate_run
    from orchestrator.errors import StageError
    from storage import RunDir

    for name in ("a", "b", "c"):
        (tmp_path / name).mkdir()
    _run_gtl(tmp_path / "a", admm_tol=0.0, max_iterations=1)
    _run_gtl(tmp_path / "b", admm_tol=0.0, max_iterations=1, seed=3)  # other training tasks, same test split
    evaluate_run(tmp_path / "a" / "run", control=False, show_progress=False)
    evaluate_run(tmp_path / "b" / "run", control=False, show_progress=False, originals_from=tmp_path / "a" / "run")
    ra, rb = RunDir(tmp_path / "a" / "run"), RunDir(tmp_path / "b" / "run")
    from orchestrator.sampling import EVALUATION_ITERATION as EV

    fa, fb = (r.evaluation_shards("originals", "trajectories", EV) for r in (ra, rb))
    assert [p.name for p in fa.recorded()] == [p.name for p in fb.recorded()] and fb.recorded()
    assert [ra.shard_entry(p)["sha256"] for p in fa.recorded()] == [rb.shard_entry(p)["sha256"] for p in fb.recorded()]
    # a run whose test split differs is refused
    cfg = yaml.safe_load((tmp_path / "b" / "gtl.yaml").read_text())
    cfg["evaluation"]["seed"] = 77
    (tmp_path / "c" / "gtl.yaml").write_text(yaml.safe_dump(cfg))
    from orchestrator.iteration import run

    run(tmp_path / "c" / "run", tmp_path / "c" / "gtl.yaml", iterations=1, show_progress=False)
    with pytest.raises(StageError, match="tasks are not this run's"):
        evaluate_run(tmp_path / "c" / "run", control=False, show_progress=False, originals_from=tmp_path / "a" / "run")
    assert not RunDir(tmp_path / "c" / "run").evaluation_shards("originals", "trajectories", EV).recorded()
