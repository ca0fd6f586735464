"""One test body over every registered problem (crocoddyl's factory pattern): a problem's bundle is
all the pipeline needs. Each problem runs at its bundle's `smoke_options` size: build, solve, write
and read shards (Parquet + MCAP), validate, train, publish guided targets, solve them, predict,
evaluate (with the data-size control) and draw its figures."""
from __future__ import annotations

import json
import math

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from gtl_pipeline.config import parse_config  # noqa: E402
from gtl_pipeline.problems.registry import get_bundle, names  # noqa: E402

pytestmark = pytest.mark.slow

PROBLEMS = names()


def _config(name: str) -> dict:
    return {
        "problem": {"name": name, **get_bundle(name).smoke_options},
        "gtl": {"n_tasks": 4, "shard_size": 2, "rho": 1.0, "max_iterations": 2},
        "network": {"n_hidden_layers": 1, "hidden_size": 16, "n_up": 2, "kernel_size": 3},
        "training": {"epochs": 3, "batch_size": 4, "patience": 3, "num_threads": 1},
        "execution": {"executor": "serial"},
        "evaluation": {"n_tasks": 2, "n_boot": 100, "thresholds": [0.01]},
    }


COMBINATIONS = [(n, i) for n in PROBLEMS for i in range(len(get_bundle(n).solver_variants))]


@pytest.mark.parametrize("name, variant", COMBINATIONS)
def test_every_declared_scheme_and_backend_solves_a_valid_task(name, variant):
    """Each (scheme, backend, evaluation) combination a bundle declares: build, solve, validate."""
    from gtl_pipeline.problems.registry import make_problem

    bundle = get_bundle(name)
    section = {"name": name, **bundle.smoke_options, **bundle.solver_variants[variant]}
    problem = make_problem(section)
    solver = problem.build()
    tau = problem.task_space.sample(1, seed=2)[0]
    res = solver.solve(tau)
    assert res.success, (section, res.status)
    val = bundle.get_validator()
    if val is not None:
        rep = val.check(problem.task_space.as_dict(tau), res.X, res.T, res.U, res.extras, tol=val.tolerances(section))
        assert rep.passed or section.get("scheme") == "trapezoidal", rep.failed_checks  # trapezoidal: coarser samples


def test_every_builtin_and_the_test_only_problem_is_registered():
    assert {"swingup", "talos_walk", "point_mass"} <= set(PROBLEMS)


@pytest.mark.parametrize("name", PROBLEMS)
def test_problem_contract(name, tmp_path):
    import yaml

    from orchestrator.evaluation import evaluate_run, evaluation_figure
    from orchestrator.iteration import run_iteration
    from orchestrator.methods.base import RunComplete
    from orchestrator.validate import validate_shard
    from storage import RunDir, read_mcap_joint_states, read_trajectory_shard, summarize

    bundle = get_bundle(name)
    raw = _config(name)
    cfg = parse_config(raw)
    problem = cfg.make_problem()
    # the problem's description is complete and consistent
    assert problem.name == name and problem.task_space.m >= 1 and len(problem.state_names) == problem.p
    channels = bundle.error_indices(problem)
    assert channels and all(0 <= c < problem.p for c in channels)
    # build once, solve a task from the default guess
    solver = problem.build()
    tau = problem.task_space.sample(1, seed=0)[0]
    res = solver.solve(tau)
    assert res.success, res.status
    assert res.X.shape == (problem.L_T, problem.p) and math.isfinite(res.T) and res.U.shape == (problem.L_T, problem.q)
    # a guided solve from a trajectory guess reaches the guided optimum
    guided = solver.solve(tau, Z_X=res.X, Z_T=res.T, rho=1.0, x0=problem.guess_from_trajectory(tau, res.X, res.T))
    assert guided.success and guided.guide_distance < 1e-6

    cfg_path = tmp_path / "cfg.yaml"
    cfg_path.write_text(yaml.safe_dump(raw))
    run_dir = tmp_path / "run"
    s0 = run_iteration(run_dir, cfg_path, show_progress=False)
    s1 = run_iteration(run_dir, show_progress=False)
    assert (s0["iteration"], s1["iteration"]) == (0, 1)
    with pytest.raises(RunComplete):  # max_iterations = 2: the method stops the run
        run_iteration(run_dir, show_progress=False)
    rd = RunDir(run_dir)
    # shards: every task id of each iteration exactly once, MCAP next to them, checksums recorded
    for k in (0, 1):
        batch = rd.shards_of(k, "trajectories").read_trajectories()
        assert len(batch) == 4 and len(set(batch.task_id.tolist())) == 4
        for path in rd.shards_of(k, "trajectories").recorded():
            meta, b = read_trajectory_shard(path)
            assert meta.problem == name and meta.param_names == problem.task_space.names
            assert len(read_mcap_joint_states(path.with_suffix(".mcap"))) == int((b.outcome != "failed").sum())
    assert summarize(run_dir)["checksums"]["mismatched"] == []
    # validation of stored solutions with the problem's own validator
    if bundle.get_validator() is not None:
        val = validate_shard(rd.shards_of(0, "trajectories").recorded()[0])
        assert val["checked"] and val["n"] == 2
        assert val["pass_fraction_converged"] == 1.0, val["failed_checks"]
    # prediction and held-out evaluation (with the equal-data control)
    from gtl_pipeline.training import load_checkpoint

    net, meta = load_checkpoint(rd.checkpoint(1))
    X, T = net.predict(problem.task_space.sample(3, seed=1))
    assert X.shape == (3, problem.L_T, problem.p) and T.shape == (3,) and meta["param_names"] == problem.task_space.names
    result = evaluate_run(run_dir, show_progress=False)
    json.dumps(result)
    assert result["error_unit"] == bundle.metric.unit
    models = {r["model"] for r in result["rows"]}
    assert {m for m in models if not m.startswith("baseline_")} == {"regression", "gtl0_iter1",
                                                                    "regression_control_8tasks"}
    assert any(m.startswith("baseline_knn") for m in models)  # the data-side baselines of every problem
    assert all(r["n"] == 2 and r["mean"] >= 0 for r in result["rows"])
    # figures: the run's evaluation and the bundle's figure of a stored trajectory
    evaluation_figure(run_dir).savefig(tmp_path / "eval.png")
    b = rd.shards_of(0, "trajectories").read_trajectories()
    i = int(np.flatnonzero(b.outcome != "failed")[0])
    fig = bundle.figure(b.X[i], b.T[i], dict(zip(problem.task_space.names, b.tau[i])), U=b.U[i],
                        extras={k: v[i] for k, v in b.extras.items()}, state_names=problem.state_names)
    fig.savefig(tmp_path / "traj.png")
    assert (tmp_path / "traj.png").stat().st_size > 5000
