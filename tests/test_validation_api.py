"""Validators found through bundles, tolerance overrides and whole-shard validation (orchestrator.validate)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gtl_pipeline.problems.registry import get_bundle
from gtl_pipeline.problems.swingup.validator import SwingupTolerances, simulate_cartpole
from tests.walking_reference import walking_reference
from gtl_pipeline.problems.talos_walk.validator import WalkingTolerances
from gtl_pipeline.validation import validate_arrays, validate_batch
from orchestrator.validate import find_run_config, validate_shard
from storage import ShardMeta, TrajectoryBatch, write_trajectory_shard

SW_NAMES = get_bundle("swingup").make_problem().task_space.names
WALK_NAMES = get_bundle("talos_walk").make_problem({"name": "talos_walk", "variant": "smooth"}).task_space.names  # the synthetic step's 8 task names
SW = get_bundle("swingup").get_validator()
WALK = get_bundle("talos_walk").get_validator()


def _row(i, tau, X, U, T, outcome="solved", extras=None):
    return {"task_id": i, "tau": tau, "X": X, "U": U, "T": T, "status": "Solve_Succeeded", "outcome": outcome,
            "start": "cold", "iterations": 10, "solve_time_s": 0.1, "wall_time_s": 0.1, "cost": 1.0,
            "guide_distance": math.nan, "extras": extras or {}}


def _swingup_upright():
    """A dynamically exact swing-up-like trajectory: simulate, then it need not end upright, so use a
    problem config that tolerates that (final_state) to isolate the residual checks."""
    X, U = simulate_cartpole([0.0, 0.3, 0.0, 0.0], lambda t: 3.0 * math.sin(5.0 * t), 2.0, 100, 0.5, 0.6, 1.0)
    return X, U[:, None]


@pytest.fixture(scope="module")
def swingup_shard(tmp_path_factory):
    X, U = _swingup_upright()
    tau = [0.5, 0.6, 1.0, 3.0, 0.3]
    meta = ShardMeta(problem="swingup", param_names=SW_NAMES, param_units=["kg", "m", "s", "s", "rad"],
                     state_names=["cart_x", "pole_theta", "cart_x_vel", "pole_theta_vel"],
                     control_names=["cart_force"], L_T=100, iteration=0)
    rows = [_row(0, tau, X, U, 2.0), _row(1, tau, X, U + 2.0, 2.0), _row(2, tau, X, U, 2.0, outcome="failed")]
    from storage import RunDir

    run = tmp_path_factory.mktemp("run")
    RunDir(run).create({"problem": {"name": "swingup", "force_max": 20.0, "cart_mass": 1.0}}, "")
    path = run / "iter_000" / "trajectories" / "shard_00000.parquet"
    path.parent.mkdir(parents=True)
    write_trajectory_shard(path, meta, TrajectoryBatch.from_rows(meta, rows))
    return path


def test_validate_shard_swingup(swingup_shard):
    tol = {"final_state": 10.0}  # the simulated rows do not end upright; isolate the dynamics checks
    out = validate_shard(swingup_shard, tolerances=tol)
    json.dumps(out)  # JSON-serialisable
    assert out["problem"] == "swingup" and out["n"] == 3
    assert [r["passed"] for r in out["trajectories"]] == [True, False, True]
    assert out["pass_fraction"] == pytest.approx(2 / 3)
    assert out["pass_fraction_converged"] == pytest.approx(1 / 2)
    assert out["by_outcome"]["failed"] == {"n": 1, "n_passed": 1, "pass_fraction": 1.0}
    assert "ode_residual_rms" in out["trajectories"][1]["failed"]
    assert out["failed_checks"]["ode_residual_rms"] == 1
    assert out["tolerances"]["final_state"] == 10.0
    # without the override every row fails its terminal condition
    assert validate_shard(swingup_shard)["pass_fraction"] == 0.0


def test_run_config_is_found_and_used(swingup_shard, tmp_path):
    assert find_run_config(swingup_shard)["force_max"] == 20.0
    assert find_run_config(tmp_path / "x.parquet") is None
    # a tighter force bound from an explicit problem config makes the rows fail on force_bound
    out = validate_shard(swingup_shard, tolerances={"final_state": 10.0}, problem_config={"force_max": 2.0})
    assert out["failed_checks"]["force_bound"] == 3


@pytest.fixture(scope="module")
def walk():
    cache = WALK.model_cache
    return cache, walking_reference(cache.get(), L_T=21, T=0.8)


def test_validate_shard_walking(walk, tmp_path):
    cache, ref = walk
    tau = [ref.tau[n] for n in WALK_NAMES]
    meta = ShardMeta(problem="talos_walk", param_names=WALK_NAMES, param_units=["m"] * 3 + ["s"] * 2 + ["", "", "kg"],
                     state_names=[f"q{i}" for i in range(12)] + [f"v{i}" for i in range(12)],
                     control_names=[f"u{i}" for i in range(12)], L_T=21, iteration=0,
                     extra_names={"base_q": list("xyz") + ["qx", "qy", "qz", "qw"],
                                  "base_v": ["vx", "vy", "vz", "wx", "wy", "wz"],
                                  "stance_wrench": ["fx", "fy", "fz", "tx", "ty", "tz"]})
    U_bad = ref.U.copy()
    U_bad[:, 9] += 10.0
    rows = [_row(0, tau, ref.X, ref.U, ref.T, extras=ref.extras), _row(1, tau, ref.X, U_bad, ref.T, extras=ref.extras)]
    path = tmp_path / "shard.parquet"
    write_trajectory_shard(path, meta, TrajectoryBatch.from_rows(meta, rows))
    out = validate_shard(path, tolerances={"periodicity": None})
    json.dumps(out)
    assert out["pass_fraction"] == 0.5
    assert out["trajectories"][1]["failed"] == ["inverse_dynamics_joints"]
    assert out["worst"]["inverse_dynamics_joints"] == pytest.approx(10.0, abs=0.5)


def test_validate_arrays_with_each_validator(walk):
    cache, ref = walk
    tau = [ref.tau[n] for n in WALK_NAMES]
    rep = validate_arrays(WALK, WALK_NAMES, tau, ref.X, ref.T, tolerances={"periodicity": None})
    assert rep.passed, rep.summary()
    X, U = _swingup_upright()
    rep = validate_arrays(SW, SW_NAMES, [0.5, 0.6, 1.0, 3.0, 0.3], X, 2.0, U)
    assert rep.failed_checks == ["final_state"]
    with pytest.raises(ValueError, match="parameter names"):
        validate_arrays(SW, SW_NAMES[:3], [0.5, 0.6, 1.0, 3.0, 0.3], X, 2.0)


def test_tolerances_from_defaults_config_and_overrides():
    assert SW.tolerances() == SwingupTolerances()
    t = WALK.tolerances({"friction_mu": 0.5}, {"cop": 0.01})
    assert isinstance(t, WalkingTolerances) and t.cop == 0.01 and t.friction_mu == 0.5
    with pytest.raises(ValueError, match="unknown walking tolerance 'cpo'"):
        WALK.tolerances(None, {"cpo": 0.01})


def test_validate_batch_of_predictions(walk):
    cache, ref = walk
    tau = np.array([[ref.tau[n] for n in WALK_NAMES]] * 2)
    X = np.stack([ref.X, ref.X])
    X[1, :, 4] -= 0.3  # leaning far forward: CoP outside the sole
    out = validate_batch(WALK, WALK_NAMES, tau, X, [ref.T, ref.T], tolerances={"periodicity": None})
    json.dumps(out)
    assert out["n"] == 2 and out["pass_fraction"] == 0.5
    assert "cop" in out["reports"][1]["failed"] and out["failed_checks"]["cop"] == 1


def test_feasibility_levels_are_reported_per_prediction():
    """A prediction 5 mrad off its initial angle fails the strict level but passes 'dynamic'; one
    50 mrad off fails both."""
    X, U = _swingup_upright()
    tau = np.array([[0.5, 0.6, 1.0, 3.0, 0.3]] * 3)
    Xs = np.stack([X, X, X])
    Xs[1, :, 1] += 0.005
    Xs[2, :, 1] += 0.05
    out = validate_batch(SW, SW_NAMES, tau, Xs, [2.0] * 3, tolerances={"final_state": 10.0})
    assert set(out["levels"]) == {"executable", "dynamic"}
    assert [r["passed"] for r in out["reports"]] == [True, False, False]
    assert [r["levels"]["dynamic"] for r in out["reports"]] == [True, True, False]
    assert out["levels"] == {"executable": pytest.approx(1 / 3), "dynamic": pytest.approx(2 / 3)}


def test_walking_predictions_get_both_feasibility_levels(walk):
    cache, ref = walk
    smooth = get_bundle("talos_walk").make_problem({"name": "talos_walk", "variant": "smooth"})
    names = smooth.task_space.names
    tau = np.array([[ref.tau[n] for n in names]] * 2)
    X = np.stack([ref.X, ref.X])
    X[1, :, 4] -= 0.3  # leaning far forward: CoP outside the sole, a dynamic failure
    out = validate_batch(WALK, names, tau, X, [ref.T, ref.T], tolerances={"periodicity": None},
                         problem_config={"name": "talos_walk", "variant": "smooth"})
    assert set(out["levels"]) == {"executable", "dynamic"}
    assert [r["levels"]["dynamic"] for r in out["reports"]] == [True, False]
