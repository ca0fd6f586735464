"""The multi-start policy (problems/multistart.py): parsing, starts, distinct optima, best-of-k, infeasible.

The solves use a small cart-pole swing-up (tens of ms each); the walking worker path is in
tests/test_talos_walk.py."""
import math

import numpy as np
import pytest

from gtl_pipeline.checks import ConfigError
from gtl_pipeline.problems import multistart as ms
from gtl_pipeline.problems.base import SolveResult
from gtl_pipeline.problems.registry import make_problem


def test_parse():
    assert ms.parse(None) is None and ms.parse(False) is None
    assert ms.parse({}) == ms.DEFAULTS and ms.parse(True) == ms.DEFAULTS
    assert ms.parse({"k": 5})["k"] == 5
    for bad, field in (({"k": 0}, "k"), ({"k": True}, "k"), ({"k": 2.0}, "k"), ({"x_tol": -1}, "x_tol"),
                       ({"kk": 3}, "kk"), ({"seed": 1.5}, "seed")):
        with pytest.raises(ConfigError, match=f"problem.multistart.{field}"):
            ms.parse(bad)
    with pytest.raises(ConfigError, match="problem.multistart"):
        ms.parse([3])
    assert ms.scalar_names(2) == ["ms_starts", "ms_converged", "ms_distinct", "ms_first_gap", "ms_reach",
                                  "ms_cost_0", "ms_cost_1"]
    assert ms.parse({"continuation": 0})["continuation"] == 0
    for bad in (-1, 1.5, True):
        with pytest.raises(ConfigError, match="problem.multistart.continuation"):
            ms.parse({"continuation": bad})
    with pytest.raises(ConfigError, match="problem.multistart.step_iter"):
        ms.parse({"step_iter": 0})


def test_nearest_is_measured_in_normalised_task_space():
    low, high = np.array([0.0, 0.0]), np.array([1.0, 100.0])
    nb = [(np.array([0.5, 0.0]), "a", 1.0), (np.array([0.0, 30.0]), "b", 1.0), (np.array([0.1, 1.0]), "c", 1.0)]
    # raw distances would pick b last; normalised, b (0.3) is nearer than a (0.5)
    assert [x[1] for x in ms.nearest(np.array([0.0, 0.0]), nb, low, high, 3)] == ["c", "b", "a"]
    assert ms.nearest(np.zeros(2), [], low, high, 2) == [] and ms.nearest(np.zeros(2), nb, low, high, 0) == []


class _Pb:
    p = 4  # two positions, two velocities


def _res(cost, shift, outcome="solved", status="Solve_Succeeded"):
    X = np.zeros((5, 4))
    X[:, 0] = shift
    return SolveResult(X=X, T=1.0, U=np.zeros((5, 1)), status=status, outcome=outcome, iterations=3,
                       solve_time_s=1.0, wall_time_s=1.0, cost=cost, guide_distance=math.nan)


def test_distinct_optima_and_spread():
    rs = [_res(10.5, 0.0), _res(10.0, 0.3), _res(10.0001, 0.301), _res(math.nan, 0.0, "failed", "Maximum_Iterations_Exceeded")]
    d = ms.distinct_optima(_Pb(), rs, x_tol=0.05, cost_tol=1e-3)
    assert d == [10.0, 10.5]  # the 2nd and 3rd are one optimum; the failed start is not one
    # same positions but a cost 5 % apart: two optima (cost_tol); far positions at equal cost: two as well
    assert len(ms.distinct_optima(_Pb(), [_res(1.0, 0.0), _res(1.05, 0.0)], 0.05, 1e-3)) == 2
    assert len(ms.distinct_optima(_Pb(), [_res(1.0, 0.0), _res(1.0, 0.2)], 0.05, 1e-3)) == 2
    m = ms.MultiStart(["a", "b", "c", "d"], [10.5, 10.0, 10.0001, math.nan], [r.status for r in rs], d, best=1)
    assert m.converged == 3 and not m.infeasible
    assert m.first_gap == pytest.approx(0.05)
    sc = m.scalars(5)
    assert sc["ms_distinct"] == 2 and sc["ms_starts"] == 4 and math.isnan(sc["ms_cost_3"]) and math.isnan(sc["ms_cost_4"])
    inf = ms.MultiStart(["a", "b"], [math.nan] * 2, ["Infeasible_Problem_Detected"] * 2, [], -1)
    assert inf.infeasible and math.isnan(inf.first_gap)
    # one start that merely ran out of iterations: failed, not infeasible
    assert not ms.MultiStart(["a", "b"], [math.nan] * 2, ["Infeasible_Problem_Detected", "Maximum_Iterations_Exceeded"],
                             [], -1).infeasible
    # ... unless the rule reads only the verdicts: two infeasible ones and a start at the limit
    st = ["Infeasible_Problem_Detected", "Maximum_Iterations_Exceeded", "Infeasible_Problem_Detected"]
    assert ms.MultiStart(list("abc"), [math.nan] * 3, st, [], -1, rule="verdicts").infeasible
    assert not ms.MultiStart(list("abc"), [math.nan] * 3, st, [], -1).infeasible
    assert not ms.MultiStart(list("ab"), [math.nan] * 2, st[:2], [], -1, rule="verdicts").infeasible  # one verdict
    assert not ms.MultiStart(list("abc"), [math.nan] * 3, st[:2] + ["Restoration_Failed"], [], -1,
                             rule="verdicts").infeasible
    with pytest.raises(ConfigError, match="problem.multistart.infeasible"):
        ms.parse({"infeasible": "some"})


@pytest.fixture(scope="module")
def swingup():
    pb = make_problem({"name": "swingup", "intervals": 20, "L_T": 40})
    return pb, pb.build()


def test_best_of_k_on_a_real_problem(swingup):
    pb, solver = swingup
    tau = np.array([0.3, 0.55, 1.5, 1.8, 0.3])
    spec = {**ms.DEFAULTS, "k": 3, "perturbation": 0.3}
    single = solver.solve(tau)
    other = solver.solve(np.array([0.3, 0.55, 1.5, 1.8, -0.3]))  # swings the other way: a diverse start
    res, m = ms.solve_multistart(solver, tau, spec, neighbours=[(np.array([0.3, 0.55, 1.5, 1.8, -0.3]), other.X, other.T)])
    assert m.starts == ["cold:cold", "neighbour", "perturbed"]
    assert res.outcome in ("solved", "acceptable") and res.start == "cold"
    finite = [c for c in m.costs if math.isfinite(c)]
    assert res.cost == min(finite) and res.cost <= single.cost * (1 + 1e-6)
    assert res.solve_time_s >= sum([0.0]) and res.scalars["ms_converged"] == len(finite)
    assert 1 <= res.scalars["ms_distinct"] <= len(finite)
    assert res.scalars["ms_cost_0"] == pytest.approx(single.cost, rel=1e-6)  # the first start is the cold one
    assert set(ms.scalar_names(3)) <= set(res.scalars) and "cost" not in res.scalars


def test_infeasible_task_is_recorded_not_failed(swingup):
    pb, solver = swingup
    tau = np.array([2.0, 2.0, 0.5, 0.5, 0.0])  # heavy, long pole, half a second, 20 N: no swing-up exists
    res, m = ms.solve_multistart(solver, tau, {**ms.DEFAULTS, "k": 2})
    assert m.statuses == ["Infeasible_Problem_Detected"] * 2
    assert res.outcome == "infeasible" and not np.isfinite(res.X).any() and math.isnan(res.cost)
    assert res.scalars["ms_converged"] == 0 and res.w is None


class _TS:
    names = ["a", "b"]
    low, high = np.array([0.0, 0.0]), np.array([1.0, 1.0])


class _StubProblem:
    """A 2-parameter task space whose feasible set ends at a = LIMIT; cold starts converge near the
    centre only, a primal-dual warm start within 0.3 of the task it came from."""

    p, task_space = 4, _TS()
    LIMIT = 0.9
    cold_verdict = True  # cold starts beyond the limit end infeasible (else at the iteration limit)

    def initial_guesses(self, tau):
        return {"half_sitting": np.zeros(3), "ik": np.ones(3)}

    def guess_from_trajectory(self, tau, X, T):
        return np.full(3, 2.0)


class _StubSolver:
    def __init__(self):
        self.problem, self.calls, self.budgets = _StubProblem(), [], []

    def solve(self, tau, x0=None, warm=None, warm_duals=False, start=None, max_iter=None):
        tau = np.asarray(tau, float)
        self.calls.append((tau.copy(), start, warm is not None))
        self.budgets.append(max_iter)
        if tau[0] > self.problem.LIMIT:
            if warm is None and not self.problem.cold_verdict:
                return _res(math.nan, 0.0, "failed", "Maximum_Iterations_Exceeded")
            return _res(math.nan, 0.0, "failed", "Infeasible_Problem_Detected")
        near = warm is not None and np.max(np.abs(tau - warm.tau)) <= 0.3
        if near or (warm is None and abs(tau[0] - 0.5) < 0.1):
            r = _res(1.0 + tau[0], tau[0])
            r.tau = tau
            return r
        return _res(math.nan, 0.0, "failed", "Maximum_Iterations_Exceeded")


def test_continuation_reaches_a_task_no_start_converges_on():
    solver = _StubSolver()
    tau = np.array([0.85, 0.5])
    res, m = ms.solve_multistart(solver, tau, {**ms.DEFAULTS, "k": 3, "continuation": 6})
    assert m.starts[:3] == ["cold:half_sitting", "cold:ik", "perturbed"] and m.starts[3:] == ["continuation"]
    assert res.outcome == "solved" and res.start == "cold" and m.reach == 1.0
    assert res.cost == pytest.approx(1.85) and res.scalars["ms_reach"] == 1.0
    cont = [c for c in solver.calls if c[1] == "continuation"]
    np.testing.assert_allclose(cont[0][0], 0.5)  # no neighbours: from the centre, solved cold
    assert all(w for _, _, w in cont[1:])  # then primal-dual steps
    # the intermediate steps have a bounded budget, the attempt at the task the solver's own
    steps = [(c[0], b) for c, b in zip(solver.calls, solver.budgets) if c[1] == "continuation" and c[2]]
    assert all((b is None) == np.allclose(t, tau) for t, b in steps) and steps[-1][1] is None
    assert res.solve_time_s == len(solver.calls)  # every solve is paid for, the intermediate ones too
    # off: the same task fails
    res0, m0 = ms.solve_multistart(_StubSolver(), tau, {**ms.DEFAULTS, "k": 3, "continuation": 0})
    assert res0.outcome == "failed" and math.isnan(m0.reach) and len(m0.starts) == 3


def test_continuation_that_stops_short_records_how_far_it_got():
    solver = _StubSolver()
    solver.problem.cold_verdict = False  # the cold starts run out of iterations: no verdict
    tau = np.array([1.0, 0.5])  # beyond the feasible set (a <= 0.9)
    res, m = ms.solve_multistart(solver, tau, {**ms.DEFAULTS, "k": 2, "continuation": 8})
    assert 0.5 < m.reach < 0.9  # the segment from the centre, solved up to a = 0.5 + 0.5 reach <= 0.9
    assert 0.5 + 0.5 * m.reach <= _StubProblem.LIMIT
    # the attempts at the task itself are starts, the intermediate tasks are not
    assert m.starts[:2] == ["cold:half_sitting", "cold:ik"] and set(m.starts[2:]) == {"continuation"}
    assert len(m.statuses) == len(m.starts) and m.statuses[2:] == ["Infeasible_Problem_Detected"] * (len(m.starts) - 2)
    assert res.outcome == "failed"  # two starts gave no verdict
    n_cont = sum(c[1] == "continuation" for c in solver.calls)
    assert n_cont > len(m.starts) - 2  # the intermediate steps were solved (and paid for) too
    assert res.solve_time_s == len(solver.calls)


def test_starts_that_agree_on_infeasibility_are_the_verdict_without_continuation():
    solver = _StubSolver()
    res, m = ms.solve_multistart(solver, np.array([1.0, 0.5]), {**ms.DEFAULTS, "k": 2, "continuation": 8})
    assert m.statuses == ["Infeasible_Problem_Detected"] * 2 and res.outcome == "infeasible"
    assert math.isnan(m.reach) and not any(c[1] == "continuation" for c in solver.calls)
