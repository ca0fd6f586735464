"""The swing-up problem through the generic interface: one NLP, many tasks, guided solves."""
import math

import numpy as np
import pytest

from gtl_pipeline.problems.swingup import SwingUpProblem, cartpole_dynamics
from tests.conftest import TINY_SWINGUP


@pytest.fixture(scope="module")
def problem_and_solver():
    pb = SwingUpProblem(TINY_SWINGUP["problem"])
    return pb, pb.build()


def test_solves_sampled_tasks_with_one_nlp(problem_and_solver):
    pb, solver = problem_and_solver
    nlp = solver._solver(guided=False, warm=None)
    taus = pb.task_space.sample(6, seed=3)
    results = [solver.solve(t) for t in taus]
    assert solver._solver(guided=False, warm=None) is nlp and len(solver._solvers) == 1  # built once, re-solved
    assert all(r.outcome == "solved" for r in results)
    for tau, r in zip(taus, results):
        t = pb.task_space.as_dict(tau)
        assert r.X.shape == (pb.L_T, 4) and r.U.shape == (pb.L_T, 1)
        assert r.X[0, 1] == pytest.approx(t["initial_angle"], abs=1e-9)
        assert abs(abs(r.X[-1, 1]) - math.pi) < 1e-6 and abs(r.X[-1, 3]) < 1e-6
        assert t["T_min"] - 1e-6 <= r.T <= t["T_max"] + 1e-6  # Ipopt relaxes bounds by ~1e-8 relative
        assert r.solve_time_s > 0 and r.iterations > 0 and math.isnan(r.guide_distance)


def test_swing_direction_follows_the_initial_lean(problem_and_solver):
    """The switching surface: the pole swings up on the side it starts leaning to."""
    pb, solver = problem_and_solver
    base = pb.task_space.sample(1, seed=0)[0]
    names = pb.task_space.names
    for th0 in (-0.3, 0.3):
        tau = base.copy()
        tau[names.index("initial_angle")] = th0
        assert np.sign(solver.solve(tau).X[-1, 1]) == np.sign(th0)


def test_samples_follow_the_dynamics(problem_and_solver):
    """The L_T samples are the Hermite interpolant: finite differences match the ODE."""
    pb, solver = problem_and_solver
    tau = pb.task_space.sample(1, seed=5)[0]
    r = solver.solve(tau)
    t = pb.task_space.as_dict(tau)
    dt = r.T / (pb.L_T - 1)
    fd = np.gradient(r.X, dt, axis=0)
    f = np.array([cartpole_dynamics(x, u[0], t["pole_mass"], t["pole_length"], 1.0) for x, u in zip(r.X, r.U)])
    err = np.abs(fd[2:-2] - f[2:-2]).max(axis=0) / (np.abs(f).max(axis=0) + 1e-9)
    assert err.max() < 0.1, err


def test_guided_solve_is_pulled_to_the_target(problem_and_solver):
    pb, solver = problem_and_solver
    tau = pb.task_space.sample(1, seed=7)[0]
    opt = solver.solve(tau)
    # Z = the optimum itself: the guided solution stays there, with D ~ 0
    same = solver.solve(tau, Z_X=opt.X, Z_T=opt.T, rho=5.0, x0=pb.guess_from_trajectory(tau, opt.X, opt.T))
    assert same.outcome == "solved" and same.guide_distance < 1e-8
    np.testing.assert_allclose(same.X, opt.X, atol=1e-5)
    # Z = the optimum shifted in angle: a larger rho pulls the solution closer to it, at a higher cost
    Z = opt.X.copy()
    Z[:, 1] += 0.3 * np.sin(np.linspace(0, np.pi, pb.L_T))
    dists, costs = [], []
    for rho in (0.1, 10.0):
        r = solver.solve(tau, Z_X=Z, Z_T=opt.T, rho=rho, x0=pb.guess_from_trajectory(tau, Z, opt.T))
        assert r.outcome == "solved"
        dists.append(r.guide_distance)
        costs.append(r.cost)
    assert dists[1] < dists[0] and costs[1] > costs[0] >= opt.cost - 1e-6


def test_warm_start_with_duals_converges_faster(problem_and_solver):
    pb, solver = problem_and_solver
    a, b = pb.task_space.sample(2, seed=11)
    b = a + 0.02 * (b - a)  # a neighbouring task
    ra = solver.solve(a)
    cold = solver.solve(b)
    warm = solver.solve(b, warm=ra, warm_duals=True)
    assert warm.outcome == "solved" and warm.start == "warm"
    assert warm.iterations < cold.iterations
    assert warm.cost == pytest.approx(cold.cost, rel=1e-5)


def test_failed_solve_is_recorded_not_raised():
    pb = SwingUpProblem({**TINY_SWINGUP["problem"], "force_max": 0.01})  # cannot swing up with 0.01 N
    r = pb.build().solve(pb.task_space.sample(1, seed=0)[0])
    assert r.outcome == "failed" and not r.success and r.status != "Solve_Succeeded"
