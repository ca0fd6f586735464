"""The elastic feasibility solve (problems/elastic.py) and its verdict in the multi-start (multistart.py).

The swing-up solves take tens of ms; one walking test (8 knots, compiled blocks) checks the compiled
route on the short / zero-sway corner, where the step cannot be done."""
import math

import numpy as np
import pytest

from gtl_pipeline.checks import ConfigError
from gtl_pipeline.problems import elastic
from gtl_pipeline.problems import multistart as ms
from gtl_pipeline.problems.registry import make_problem

FEASIBLE = np.array([0.3, 0.55, 1.5, 1.8, 0.0])
INFEASIBLE = np.array([2.0, 2.0, 0.5, 0.5, 0.0])  # heavy, long pole, half a second, 20 N: no swing-up exists


@pytest.fixture(scope="module")
def swingup():
    pb = make_problem({"name": "swingup", "intervals": 20, "L_T": 40})
    return pb, pb.build()


def test_parse_elastic_keys():
    assert ms.parse({})["elastic"] is False and ms.parse({})["elastic_tol"] == 1e-4
    assert ms.parse({"elastic": True})["elastic"] is True and ms.parse({"elastic": "all"})["elastic"] == "all"
    for bad in ("yes", 1, 0, None, "failed"):
        with pytest.raises(ConfigError, match="problem.multistart.elastic:"):
            ms.parse({"elastic": bad})
    for bad in (0, -1e-3, True, "1e-4", math.inf):
        with pytest.raises(ConfigError, match="problem.multistart.elastic_tol"):
            ms.parse({"elastic_tol": bad})
    assert ms.scalar_names(2) == ms.scalar_names(2, False)  # off: the columns as before
    assert ms.scalar_names(2, True)[-2:] == ["ms_violation", "ms_violation_group"]


def test_feasible_task_has_zero_violation_infeasible_one_does_not(swingup):
    pb, solver = swingup
    ep = elastic.elastic_problem(solver)
    assert elastic.elastic_problem(solver) is ep  # built once per solver
    lbw, ubw, _, _ = solver.tr.bounds(FEASIBLE)
    ok = elastic.solve_elastic(solver, FEASIBLE)
    assert ok.status == "Solve_Succeeded" and ok.violation < 1e-6 and ok.start_violation > 1.0
    assert ok.violated(1e-4) == [] and np.all(ok.w >= lbw - 1e-9) and np.all(ok.w <= ubw + 1e-9)  # bounds hard
    bad = elastic.solve_elastic(solver, INFEASIBLE)
    assert bad.status == "Solve_Succeeded" and bad.violation > 0.1 and bad.worst_group == "constraints"
    assert bad.violated(1e-4) == ["constraints"] and bad.l1 >= bad.violation
    # the reported violation is that of the returned point, measured apart from the elastic NLP
    assert ep.violation(bad.w, INFEASIBLE) == pytest.approx(bad.violation)
    # from Ipopt's own infeasible end point: a violation of the same order, never above where it started
    r = solver.solve(INFEASIBLE)
    again = elastic.solve_elastic(solver, INFEASIBLE, r.w, start="iterate")
    assert again.violation <= again.start_violation + 1e-9 and again.violation > 0.1


def test_multistart_records_infeasible_with_the_violation(swingup):
    """Starts stopped by the iteration limit give no verdict (rule 'all'): off, the task is 'failed';
    on, the elastic solve decides 'infeasible' and the continuation is not run."""
    _, solver = swingup
    spec = {**ms.DEFAULTS, "k": 2, "start_iter": 10, "continuation": 0}
    off, m_off = ms.solve_multistart(solver, INFEASIBLE, spec)
    assert off.outcome == "failed" and "ms_violation" not in off.scalars
    res, m = ms.solve_multistart(solver, INFEASIBLE, {**spec, "elastic": True, "continuation": 6})
    assert m.statuses == ["Maximum_Iterations_Exceeded"] * 2 and m.starts == m_off.starts  # no continuation
    assert res.outcome == "infeasible" and math.isnan(res.cost) and not np.isfinite(res.X).any()
    assert res.scalars["ms_violation"] > 0.1 and res.scalars["ms_violation_group"] == 0
    assert elastic.group_names(solver)[int(res.scalars["ms_violation_group"])] == m.elastic.worst_group
    assert res.solve_time_s > m.elastic.solve_time_s > 0  # the elastic solve is paid for by the row
    # a tolerance above the violation: not infeasible, the elastic point is one more start
    _, m_tol = ms.solve_multistart(solver, INFEASIBLE, {**spec, "elastic": True, "elastic_tol": 1e3})
    assert m_tol.starts[-1] == "elastic" and not m_tol.infeasible


def test_failed_task_converges_from_the_elastic_point(swingup):
    """A feasible task whose starts all stop at a tight budget: the elastic point is feasible, and the
    original NLP from it converges within the same budget."""
    _, solver = swingup
    spec = {**ms.DEFAULTS, "k": 2, "start_iter": 8, "continuation": 0}
    off, _ = ms.solve_multistart(solver, FEASIBLE, spec)
    assert off.outcome == "failed"
    res, m = ms.solve_multistart(solver, FEASIBLE, {**spec, "elastic": True})
    assert m.starts == ["cold:cold", "perturbed", "elastic"] and m.statuses[-1] == "Solve_Succeeded"
    assert res.outcome == "solved" and res.scalars["ms_violation"] < 1e-6 and m.best == 2
    assert res.cost == pytest.approx(solver.solve(FEASIBLE).cost, rel=1e-6)


def test_rule_verdict_skips_the_elastic_solve_unless_all(swingup):
    _, solver = swingup
    spec = {**ms.DEFAULTS, "k": 2, "elastic": True}
    res, m = ms.solve_multistart(solver, INFEASIBLE, spec)  # both starts: Infeasible_Problem_Detected
    assert res.outcome == "infeasible" and m.elastic is None and math.isnan(res.scalars["ms_violation"])
    res, m = ms.solve_multistart(solver, INFEASIBLE, {**spec, "elastic": "all"})
    assert res.outcome == "infeasible" and res.scalars["ms_violation"] > 0.1


@pytest.mark.slow
def test_walking_corner_is_infeasible_by_its_pelvis_sway(tmp_path):
    """Compiled blocks (8 knots), through the worker: duration 0.5 s at zero sway cannot put the mean
    pelvis over the stance foot (README: the lateral acceleration friction allows); its row says so,
    with the violation and the group (pelvis_sway), while the centre task converges (violation NaN:
    no elastic solve ran) and the elastic solve there finds ~0."""
    from gtl_pipeline.problems.talos_walk import TalosWalkProblem
    from storage import ShardMeta, TaskBatch, read_trajectory_shard, write_task_shard
    from workers.solve_shard import solve_shard, solver_for

    cfg = {"name": "talos_walk", "knots": 8, "L_T": 50,
           "multistart": {"k": 1, "start_iter": 40, "continuation": 0, "elastic": True}}
    pb = TalosWalkProblem(cfg)
    ts = pb.task_space
    centre = dict(zip(ts.names, 0.5 * (ts.low + ts.high)))
    corner = np.array([{**centre, "duration": 0.5, "pelvis_sway": 0.0}[n] for n in ts.names])
    tau = np.stack([np.array([centre[n] for n in ts.names]), corner])
    meta = ShardMeta(**pb.describe(), iteration=0)
    task = write_task_shard(tmp_path / "tasks.parquet", meta, TaskBatch(task_id=[0, 1], iteration=0, tau=tau))
    solve_shard(task, tmp_path / "out.parquet", cfg, write_mcap=False)
    m, b = read_trajectory_shard(tmp_path / "out.parquet")
    assert m.scalar_names[-2:] == ["ms_violation", "ms_violation_group"]
    assert list(b.outcome) == ["solved", "infeasible"] and not np.isfinite(b.X[1]).any()
    v, grp = b.scalars["ms_violation"], b.scalars["ms_violation_group"]
    assert math.isnan(v[0]) and math.isnan(grp[0]) and v[1] > 1e-2
    _, solver, _ = solver_for(cfg)  # the worker's solver (built once per process)
    assert elastic.group_names(solver)[int(grp[1])] == "pelvis_sway"
    e = elastic.solve_elastic(solver, corner)
    assert e.violated(1e-4)[0] == "pelvis_sway" and e.raw["pelvis_sway"] > 0.01  # metres out of reach
    assert elastic.solve_elastic(solver, tau[0]).violation < 1e-6


def test_an_elastic_solve_that_stops_early_decides_nothing(swingup, monkeypatch):
    """A violation above the tolerance from an elastic solve that did not converge is an upper bound
    only: recorded, but the task stays 'failed' (the rule and the continuation decide, as off)."""
    _, solver = swingup
    stub = elastic.ElasticResult(violation=1.0, l1=1.0, groups={"constraints": 1.0}, raw={"constraints": 1.0},
                                 w=None, status="Maximum_Iterations_Exceeded", iterations=500, solve_time_s=0.5,
                                 wall_time_s=0.5, start="cold", worst_group="constraints")
    monkeypatch.setattr(elastic, "solve_elastic", lambda *a, **k: stub)
    spec = {**ms.DEFAULTS, "k": 2, "start_iter": 10, "continuation": 0, "elastic": True}
    res, m = ms.solve_multistart(solver, INFEASIBLE, spec)
    assert res.outcome == "failed" and res.scalars["ms_violation"] == 1.0 and not m.elastic_decides
    assert m.starts == ["cold:cold", "perturbed"]  # no elastic start either
