"""Numpy re-check of cart-pole swing-ups: on RK4 simulations (independent of the problem code) and on
real solves of the swing-up problem."""
from __future__ import annotations

import math

import numpy as np
import pytest

from gtl_pipeline.problems.swingup.validator import SwingupTolerances, validate_swingup_trajectory
from gtl_pipeline.problems.swingup.validator import cartpole_accelerations, simulate_cartpole

TAU = {"pole_mass": 0.5, "pole_length": 0.6, "T_min": 1.0, "T_max": 3.0, "initial_angle": 0.3}


@pytest.fixture(scope="module")
def sim():
    u = lambda t: 3.0 * math.sin(5.0 * t)  # noqa: E731
    X, U = simulate_cartpole([0.0, 0.3, 0.0, 0.0], u, 2.0, 200, 0.5, 0.6, 1.0)
    return X, U[:, None], 2.0


def test_mass_matrix_form_matches_closed_form():
    """The 2x2 Lagrangian system against the textbook closed form (point-mass pole)."""
    rng = np.random.default_rng(0)
    X = rng.normal(size=(20, 4))
    u = rng.normal(size=20) * 5
    m, l, M, g = 0.4, 0.7, 1.0, 9.81
    acc = cartpole_accelerations(X, u, m, l, M)
    s, c, dth = np.sin(X[:, 1]), np.cos(X[:, 1]), X[:, 3]
    ddx = (u + m * s * (l * dth**2 + g * c)) / (M + m * s**2)
    ddth = (-u * c - m * l * dth**2 * c * s - (M + m) * g * s) / (l * (M + m * s**2))
    np.testing.assert_allclose(acc[:, 0], ddx, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(acc[:, 1], ddth, rtol=1e-12, atol=1e-12)


def test_simulated_trajectory_satisfies_the_dynamics(sim):
    X, U, T = sim
    rep = validate_swingup_trajectory(TAU, X, T, U)
    # it is a true solution of the ODE that does not swing up: only the terminal condition fails
    assert rep.failed_checks == ["final_state"]
    assert rep.violations["ode_residual_rms"] < 0.1 * SwingupTolerances().ode_residual_rms
    rep = validate_swingup_trajectory(TAU, X, T)  # prediction form: underactuation residual
    assert rep.failed_checks == ["final_state"]
    assert "underactuation_residual" in rep.violations and "ode_residual" not in rep.violations


@pytest.mark.parametrize("change, expected", [
    ("force", "ode_residual_rms"),
    ("length", "ode_residual_rms"),
    ("time", "ode_residual_rms"),
])
def test_model_errors_fail(sim, change, expected):
    X, U, T = sim
    tau = dict(TAU)
    if change == "force":
        U = U + 2.0
    elif change == "length":
        tau["pole_length"] *= 1.1
    elif change == "time":
        T = T * 1.05
    rep = validate_swingup_trajectory(tau, X, T, U)
    assert expected in rep.failed_checks
    if change != "force":
        assert "underactuation_residual_rms" in validate_swingup_trajectory(tau, X, T).failed_checks


def test_boundary_and_bound_checks(sim):
    X, U, T = sim
    tau = dict(TAU, initial_angle=0.2, T_max=1.5)
    U2 = U.copy()
    U2[50] = 25.0
    X2 = X.copy()
    X2[:, 0] += 1.6  # cart beyond the 1.5 m track (a constant shift keeps the ODE satisfied)
    rep = validate_swingup_trajectory(tau, X2, T, U2, constants={"force_max": 20.0, "track_half_length": 1.5})
    failed = set(rep.failed_checks)
    assert {"initial_state", "final_state", "duration", "force_bound", "track_bound"} <= failed
    assert rep.violations["force_bound"] == pytest.approx(5.0)
    assert rep.violations["duration"] == pytest.approx(0.5)
    assert rep.violations["initial_state"] == pytest.approx(1.6)


def test_upright_end_passes_both_ways():
    X = np.zeros((50, 4))
    X[:, 1] = np.linspace(0.0, -math.pi, 50)
    X[:, 3] = -math.pi / 2.0  # consistent with the positions over T = 2
    rep = validate_swingup_trajectory(dict(TAU, initial_angle=0.0), X, 2.0)
    assert rep.violations["final_state"] == pytest.approx(math.pi / 2.0)  # still moving at the end
    X[-1, 3] = 0.0
    assert validate_swingup_trajectory(dict(TAU, initial_angle=0.0), X, 2.0).violations["final_state"] < 1e-12


@pytest.fixture(scope="module")
def solved():
    from gtl_pipeline.problems.swingup import SwingUpProblem

    prob = SwingUpProblem({"task_space": {"T_min": [0.8, 2.5], "T_max": [2.5, 4.0]}})
    solver = prob.build()
    out = []
    for tau in ([0.5, 0.6, 1.5, 2.5, 0.3], [0.2, 0.4, 1.0, 2.6, -0.8]):
        res = solver.solve(np.array(tau))
        assert res.outcome == "solved", res.status
        out.append((dict(zip(prob.task_space.names, tau)), res, prob.opts))
    return out


def test_real_solutions_pass(solved):
    for tau, res, opts in solved:
        rep = validate_swingup_trajectory(tau, res.X, res.T, res.U, constants=opts)
        assert rep.passed, rep.summary()
        assert validate_swingup_trajectory(tau, res.X, res.T, constants=opts).passed
        # perturbations of a real solution are caught
        assert not validate_swingup_trajectory(tau, res.X, res.T, res.U + 2.0, constants=opts).passed
        X = res.X.copy()
        X[:, 1] *= 1.05
        assert not validate_swingup_trajectory(tau, X, res.T, constants=opts).passed
