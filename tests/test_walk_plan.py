"""Walks of the optimum as simulation/walk_plan.py plans them: a failed solve is never executed
blindly (the executor refuses it, the planner falls back and records it), and a task change gets a
transition step that starts where the previous step ends and ends on the new task's periodic orbit.
Reduced walking problem (8 knots, as tests/test_talos_walk.py); real solves, no stand-ins."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from gtl_pipeline.problems.talos_walk import TalosWalkProblem
from gtl_pipeline.robots.mirror import mirror_q
from gtl_pipeline.simulation.walk import PlannedStep
from gtl_pipeline.simulation.walk_plan import PERIODIC_ROWS, WalkPlanner, plan_summary, transition_bounds

CONFIG = {"name": "talos_walk", "knots": 8, "L_T": 50}
FIXTURE = Path(__file__).parent / "data" / "walk_centre_optimum.npz"


def _centre(pb, **changes):
    t = dict(zip(pb.task_space.names, 0.5 * (pb.task_space.low + pb.task_space.high)))
    t.update(step_height=0.0, ground_slope=0.0, **changes)
    return t


@pytest.fixture(scope="module")
def planner():
    return WalkPlanner(TalosWalkProblem(CONFIG))


def test_the_executor_refuses_a_failed_solve():
    pytest.importorskip("mujoco")
    from gtl_pipeline.simulation.model import SimModel, morphology_of
    from gtl_pipeline.simulation.walk import UnconvergedPlan, simulate_walk

    z = np.load(FIXTURE)
    tau = dict(zip([str(n) for n in z["param_names"]], z["tau"].tolist()))
    good = PlannedStep(tau=tau, X=z["X"], T=float(z["T"]), U=z["U"], base_v0=z["extra_base_v"][0], converged=True)
    bad = good.with_record(converged=False)
    sim = SimModel.build(morphology_of(tau))
    with pytest.raises(UnconvergedPlan, match=r"steps \[1\]"):
        simulate_walk(sim, [good, bad])
    log = simulate_walk(sim, [bad], execute_unconverged=True)  # only when asked: a measurement of that plan
    assert log.steps_completed == 1


def test_transition_bounds_fix_both_ends_and_release_periodicity():
    pb = TalosWalkProblem(CONFIG)
    tr = pb.transcribe()
    t = _centre(pb)
    tau = np.array([t[n] for n in pb.task_space.names])
    rng = np.random.default_rng(0)
    lbw0, ubw0, lbg0, ubg0 = tr.bounds(tau)
    finite = np.isfinite(lbw0) & np.isfinite(ubw0)
    w_mid = pb.split_numeric(np.where(finite, 0.5 * (np.where(finite, lbw0, 0) + np.where(finite, ubw0, 0)), 0.0))
    start = np.concatenate([w_mid["q"][:, 0], rng.uniform(-0.1, 0.1, 12)])
    end = np.concatenate([mirror_q(w_mid["q"][:, -1]), rng.uniform(-0.1, 0.1, 12)])
    lbw, ubw, lbg, ubg = transition_bounds(pb, tr, tau, start, end)
    lo, hi = pb.split_numeric(lbw), pb.split_numeric(ubw)
    for part in (lo, hi):
        np.testing.assert_allclose(part["q"][:, 0], start[:12])
        np.testing.assert_allclose(part["v"][:, 0], start[12:])
        np.testing.assert_allclose(part["q"][:, -1], mirror_q(end[:12]))  # the next step starts at mirror(q_N)
        np.testing.assert_allclose(part["vplus"].ravel()[6:], mirror_q(end[12:]))
    changed = np.flatnonzero((lbw != lbw0) | (ubw != ubw0))
    assert len(changed) == 48  # q0, v0, q_N, v+ joints: nothing else
    rows = [(a, b) for name, a, b in tr.constraint_groups if name in PERIODIC_ROWS]
    assert sum(b - a for a, b in rows) == 24
    free = np.zeros(len(lbg), bool)
    for a, b in rows:
        free[a:b] = True
    assert np.all(np.isinf(lbg[free])) and np.all(np.isinf(ubg[free]))
    np.testing.assert_array_equal(lbg[~free], lbg0[~free])
    np.testing.assert_array_equal(ubg[~free], ubg0[~free])


@pytest.mark.slow  # walking solves
def test_a_task_change_gets_a_transition_step_that_joins_both_orbits(planner):
    pb = planner.problem
    a = _centre(pb, step_length=0.12, duration=0.95)
    b = _centre(pb, step_length=0.16, duration=0.80)
    steps = planner.plan_walk([a, b, b])
    pa, pbb = planner.periodic(a), planner.periodic(b)
    assert pa.converged and pbb.converged
    assert not steps[0].transition and steps[2] is pbb  # the same task again: its periodic optimum
    t = steps[1]
    assert t.transition and t.converged and t.tau == b and t.T == pytest.approx(b["duration"])
    np.testing.assert_allclose(t.X[0], pa.X[0], atol=1e-6)  # starts where step 0 ends (a's orbit)
    # ends where b's periodic step ends: its own start mirrored (joints, pre-impact positions)
    np.testing.assert_allclose(t.X[-1, :12], pbb.X[-1, :12], atol=1e-6)
    assert np.max(np.abs(pa.X[0] - pbb.X[0])) > 1e-2  # the periodic optima alone would not meet
    assert plan_summary(steps)["transitions"] == 1


@pytest.mark.slow  # walking solves
def test_a_failed_solve_falls_back_and_says_so(planner):
    pb, solver = planner.problem, planner.solver
    a = _centre(pb, step_length=0.12, duration=0.95)
    b = _centre(pb, step_length=0.15, duration=0.85)
    tau_b = np.array([b[n] for n in pb.task_space.names])
    failed = solver.solve(tau_b, max_iter=3)  # a real solve stopped before convergence
    assert not failed.success
    p_fail = PlannedStep.from_solution(b, failed)
    wp = WalkPlanner(pb, transitions=False)
    wp._solver = solver  # the same built NLP
    steps = wp.plan_walk([a, b], periodic=[planner.periodic(a), p_fail])
    s = steps[1]
    assert s.converged and s.requested == b  # recorded: what was asked for
    assert s.fallback == "continuation" or s.fallback.startswith("nearest")
    if s.fallback == "continuation":
        assert s.tau == b
    else:  # the nearest task solved on the way from a to b
        ta = np.array([a[n] for n in pb.task_space.names])
        tb = np.array([s.tau[n] for n in pb.task_space.names])
        assert np.all(np.minimum(ta, tau_b) - 1e-12 <= tb) and np.all(tb <= np.maximum(ta, tau_b) + 1e-12)
    assert plan_summary(steps)["unconverged"] == 0
    without = WalkPlanner(pb, fallback=False, transitions=False)
    without._solver = solver
    assert without.plan_walk([a, b], periodic=[planner.periodic(a), p_fail])[1] is p_fail


def test_corner_margin_raises_the_swing_soles_corner_rows_and_fades_before_touchdown():
    from gtl_pipeline.problems.talos_walk.profile import corner_margin_profile

    assert corner_margin_profile(0.5, 0.005) == 0.005 and corner_margin_profile(0.9, 0.005) == pytest.approx(0.005)
    assert corner_margin_profile(0.95, 0.005) == pytest.approx(0.0025) and corner_margin_profile(1.0, 0.005) == 0.0
    base = TalosWalkProblem(CONFIG).transcribe()
    pb = TalosWalkProblem({**CONFIG, "corner_margin": 0.005})
    tr = pb.transcribe()
    t = _centre(pb)
    tau = np.array([t[n] for n in pb.task_space.names])
    lbg0, lbg = base.bounds(tau)[2], tr.bounds(tau)[2]
    groups = {name: [] for name, _, _ in tr.constraint_groups}
    for name, a, b in tr.constraint_groups:
        groups[name].append((a, b))
    knots = [lbg[a:b] for a, b in groups["sole_corners_above_terrain"]]  # interior knots 1..N-1, 4 corners each
    N = pb.N
    assert len(knots) == N - 1
    for k, rows in enumerate(knots, start=1):
        np.testing.assert_allclose(rows, corner_margin_profile(k / N, 0.005))
    mids = [lbg[a:b] for a, b in groups["sole_corners_above_terrain_midpoint"]]
    for k, rows in enumerate(mids):
        np.testing.assert_allclose(rows, corner_margin_profile((k + 0.5) / N, 0.005))
    other = np.ones(len(lbg), bool)
    for name in ("sole_corners_above_terrain", "sole_corners_above_terrain_midpoint"):
        for a, b in groups[name]:
            other[a:b] = False
    np.testing.assert_array_equal(lbg[other], lbg0[other])  # nothing else changes


def test_transition_bounds_with_a_free_end_a_clipped_start_and_released_start_rows():
    pb = TalosWalkProblem(CONFIG)
    tr = pb.transcribe()
    t = _centre(pb)
    tau = np.array([t[n] for n in pb.task_space.names])
    lbw0, ubw0, lbg0, ubg0 = tr.bounds(tau)
    lo0 = pb.split_numeric(lbw0)
    start = np.concatenate([lo0["q"][:, 0] - 1e-3, np.zeros(12)])  # 1 mrad below the joint bounds: a measurement
    with pytest.raises(ValueError, match="start state is 0.001 outside"):
        transition_bounds(pb, tr, tau, start, None)
    lbw, ubw, lbg, ubg = transition_bounds(pb, tr, tau, start, None, start_tolerance=np.inf,
                                           release_at_start=("trailing_foot_lift", "pelvis_tilt"))
    np.testing.assert_allclose(pb.split_numeric(lbw)["q"][:, 0], lo0["q"][:, 0])  # clipped into the box
    changed = np.flatnonzero((lbw != lbw0) | (ubw != ubw0))
    assert len(changed) == 24  # q0, v0 only: the end is free
    released = np.flatnonzero(np.isinf(lbg) & np.isinf(ubg) & ~(np.isinf(lbg0) & np.isinf(ubg0)))
    groups = [(n, a, b) for n, a, b in tr.constraint_groups]
    lift = [(a, b) for n, a, b in groups if n == "trailing_foot_lift"]
    tilt = [(a, b) for n, a, b in groups if n == "pelvis_tilt"]
    periodic = [(a, b) for n, a, b in groups if n in PERIODIC_ROWS]
    expected = sorted(i for a, b in [lift[0], tilt[0], *periodic] for i in range(a, b))
    assert released.tolist() == expected  # knot 0's lift and tilt rows, the periodicity: nothing else
    assert len(tilt) > 1 and np.isfinite(lbg[tilt[1][0]])  # the tilt rows of the other knots stay
    with pytest.raises(ValueError, match="no row groups"):
        transition_bounds(pb, tr, tau, start, None, start_tolerance=np.inf, release_at_start=("no_such_rows",))
    with pytest.raises(ValueError, match="start state"):
        transition_bounds(pb, tr, tau, np.full(24, np.nan), None, start_tolerance=np.inf)  # NaN: refused


def test_orbit_ends_of_periodic_and_transition_steps():
    from gtl_pipeline.simulation.replan import orbit_ends

    def step(x0, tau, transition=False):
        X = np.full((5, 24), float(x0))
        return PlannedStep(tau=tau, X=X, T=0.9, U=np.zeros((5, 12)), converged=True, transition=transition)

    a, b, c = {"step_length": 0.1}, {"step_length": 0.2}, {"step_length": 0.3}
    steps = [step(1, a), step(2, b, True), step(3, b), step(4, c, True), step(5, a, True), step(6, a),
             step(7, b, True)]
    ends = orbit_ends(steps)
    assert ends[0][0] == 1  # periodic: its own start
    assert ends[1][0] == 3  # a transition onto b's orbit: the next periodic step of b starts there
    assert ends[2][0] == 3
    assert ends[3][0] == 5  # the next step is a transition out of c's orbit: it starts on it
    assert ends[4][0] == 6
    assert ends[5][0] == 6
    assert ends[6] is None  # the last transition: its orbit is not known here, the end is free


@pytest.mark.slow  # walking solves
def test_a_step_replanned_from_a_perturbed_state_starts_there_and_ends_on_its_orbit(planner):
    from gtl_pipeline.simulation.replan import StateReplanner

    pb = planner.problem
    a = _centre(pb, step_length=0.12, duration=0.95)
    p = planner.periodic(a)
    assert p.converged
    rng = np.random.default_rng(1)
    state = p.X[0].copy()
    state[:12] += rng.uniform(-3e-3, 3e-3, 12)  # a measured start: off the plan by the tracking error
    state[12:] += rng.uniform(-0.05, 0.05, 12)
    for velocity in ("measured", "planned"):
        rp = StateReplanner(pb, [p, p], velocity=velocity, solver=planner.solver)
        out = rp(1, state, p)
        rec = rp.records[-1]
        assert out is not None and rec.converged and rec.end_fixed, rec
        np.testing.assert_allclose(out.X[0, :12], state[:12], atol=1e-8)
        np.testing.assert_allclose(out.X[0, 12:], state[12:] if velocity == "measured" else p.X[0, 12:], atol=1e-8)
        np.testing.assert_allclose(out.X[-1, :12], p.X[-1, :12], atol=1e-6)  # back on the orbit at the end
        assert rec.dq_start == pytest.approx(np.max(np.abs(state[:12] - p.X[0, :12])))
    with pytest.raises(ValueError, match="velocity"):
        StateReplanner(pb, [p], velocity="guessed", solver=planner.solver)


@pytest.mark.slow  # walking solves and repairs
def test_repaired_predictions_walks_are_planned_like_the_optimums(planner, tmp_path):
    """closed_loop.py compare --repair-walks: each task's periodic step is the planner's repair, then
    the optimum's fallbacks and transition steps (sources.RepairedWalkSource)."""
    import torch

    from gtl_pipeline.config import parse_config
    from gtl_pipeline.network import TrajectoryNet
    from gtl_pipeline.planner import Planner
    from gtl_pipeline.simulation.sources import RepairedWalkSource
    from gtl_pipeline.training import save_checkpoint

    pb = planner.problem
    a = _centre(pb, step_length=0.12, duration=0.95)
    b = _centre(pb, step_length=0.16, duration=0.80)
    raw = {"problem": dict(CONFIG), "network": {"n_hidden_layers": 1, "hidden_size": 16, "n_up": 3, "kernel_size": 3},
           "training": {"num_threads": 1}}
    cfg = parse_config(raw)
    ts = pb.task_space
    sols = [planner.periodic(t) for t in (a, b)]
    tau = np.stack([[t[n] for n in ts.names] for t in (a, b)])
    torch.manual_seed(0)
    net = TrajectoryNet(ts.m, pb.p, pb.L_T, cfg.network)
    net.fit_normalisation(tau, np.stack([s.X for s in sols]), np.array([s.T for s in sols]))  # predicts ~ their mean
    ckpt = tmp_path / "W0.pt"
    save_checkpoint(ckpt, net, {"problem": pb.name, "state_names": pb.state_names, "param_names": ts.names,
                                "param_low": [float(v) for v in ts.low], "param_high": [float(v) for v in ts.high],
                                "iteration": 0})
    src = RepairedWalkSource(Planner.load(ckpt, problem_config=raw, torch_threads=1), repair_iterations=150)
    src.walks._solver = planner.solver  # the same built NLP for the transitions
    steps = src.plan_walk([a, b, b])
    assert len(src.converged) == 3 and all(src.converged)  # three repairs, one per task
    assert not steps[0].transition and not steps[2].transition and steps[2].source == src.name
    t = steps[1]
    assert t.transition and t.converged and t.tau == b
    np.testing.assert_allclose(t.X[0], steps[0].X[0], atol=1e-6)  # from where the first repaired step ends
    np.testing.assert_allclose(t.X[-1, :12], steps[2].X[-1, :12], atol=1e-6)  # onto the repaired b's orbit
    assert plan_summary(steps)["transitions"] == 1 and plan_summary(steps)["unconverged"] == 0


@pytest.mark.parametrize("policy", ["blend", "repeat"])
def test_a_failed_transition_blends_in_the_new_orbit_or_repeats_the_step_before(policy, monkeypatch):
    """What a walk executes where a transition step does not converge (WalkPlanner.transition is
    made to fail here: the policy after it is what is tested; no solve runs)."""
    z = np.load(FIXTURE)
    names = [str(n) for n in z["param_names"]]
    ta = dict(zip(names, z["tau"].tolist()))
    tb = {**ta, "step_length": ta["step_length"] + 0.01}
    a = PlannedStep(tau=ta, X=z["X"], T=float(z["T"]), U=z["U"], base_v0=z["extra_base_v"][0], converged=True)
    Xb = z["X"].copy()
    Xb[:, :12] += 0.01  # another orbit: it does not start where a's ends
    b = dataclasses.replace(a, tau=tb, X=Xb)
    wp = WalkPlanner(TalosWalkProblem(CONFIG), failed_transition=policy)
    calls = []
    monkeypatch.setattr(wp, "transition", lambda prev, step: calls.append((prev, step)) or None)
    steps = wp.plan_walk([ta, tb, tb], periodic=[a, b, b])
    if policy == "blend":
        assert steps[1].X is Xb and steps[1].fallback == "transition failed" and steps[2] is b
        assert len(calls) == 1  # the robot is on b's orbit after the blend
    else:
        for s in steps[1:]:  # a again, with b recorded as asked for; the change is tried at every step
            assert s.X is a.X and s.fallback == "transition failed; repeat" and s.requested == tb
            assert not s.transition
        assert len(calls) == 2 and all(prev is a for prev, _ in calls)
    with pytest.raises(ValueError, match="failed_transition"):
        WalkPlanner(TalosWalkProblem(CONFIG), failed_transition="jump")
