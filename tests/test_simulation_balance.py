"""Balance feedback on top of the joint tracker (gtl_pipeline/simulation/balance.py): it acts on the
measured state only, stays within the torque limits, leaves an undisturbed walk close to the plan,
and recovers pushes that the joint tracker alone falls from. The plan is the shipped fixture (the
centre task's optimum, tests/test_simulation.py)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")

from gtl_pipeline.simulation.balance import BalanceFeedback, BalanceGains  # noqa: E402
from gtl_pipeline.simulation.metrics import binomial_interval, summarise, walk_metrics  # noqa: E402
from gtl_pipeline.simulation.model import SimModel, morphology_of  # noqa: E402
from gtl_pipeline.simulation.walk import PlannedStep, simulate_walk  # noqa: E402

FIXTURE = Path(__file__).parent / "data" / "walk_centre_optimum.npz"


@pytest.fixture(scope="module")
def centre():
    z = np.load(FIXTURE)
    tau = dict(zip([str(n) for n in z["param_names"]], z["tau"].tolist()))
    step = PlannedStep(tau=tau, X=z["X"], T=float(z["T"]), U=z["U"], base_v0=z["extra_base_v"][0])
    return step, SimModel.build(morphology_of(tau))


def test_inactive_gains_are_the_joint_tracker_alone(centre):
    step, sim = centre
    a = simulate_walk(sim, [step] * 2)
    b = simulate_walk(sim, [step] * 2, balance=BalanceFeedback(sim, BalanceGains.off()))
    np.testing.assert_array_equal(a.q, b.q)
    assert not np.any(b.correction)


def test_an_undisturbed_walk_stays_close_to_the_plan(centre):
    step, sim = centre
    log = simulate_walk(sim, [step] * 4, balance=BalanceFeedback(sim))
    m = walk_metrics(log)
    assert not m["fell"] and m["steps_completed"] == 4
    # the feedback reacts to measured errors only: on the plan's own walk they are small
    assert m["correction_p95_rad"] < 0.01 and m["tracking_p95_rad"] < 0.01
    assert abs(m["speed_ratio"] - 1.0) < 0.05


@pytest.mark.parametrize("force", [(300.0, 0.0), (-400.0, 0.0)], ids=["forward", "backward"])
def test_a_push_the_joint_tracker_falls_from_is_recovered(centre, force):
    step, sim = centre
    push = (0.6, 0.1, *force)  # 30-40 N s on the pelvis in the first step's single support
    joint = walk_metrics(simulate_walk(sim, [step] * 6, push=push))
    log = simulate_walk(sim, [step] * 6, balance=BalanceFeedback(sim), push=push)
    bal = walk_metrics(log)
    assert joint["fell"], "the push no longer tips the joint tracker over: pick a harder one"
    assert not bal["fell"] and bal["steps_completed"] == 6
    # the correction is a joint-target offset; the servo's torque stays within the motors' limits
    assert np.all(np.abs(log.torque) <= sim.tau_max + 1e-6)
    assert bal["correction_p95_rad"] > joint["correction_p95_rad"] == 0.0


def test_the_feedback_turns_the_stance_leg_against_a_measured_tilt(centre):
    """Tilt the whole robot forward about the stance sole: the stance-leg correction turns the pelvis
    back (a negative pitch rate of the pelvis relative to the sole) and the swing sole is levelled."""
    import mujoco
    import pinocchio as pin

    from gtl_pipeline.simulation.walk import NJ, initial_state

    step, sim = centre
    fb = BalanceFeedback(sim, BalanceGains(torso_kp=0.5, torso_kd=0.02, level_k=1.0, step_k=0.0, ankle_d=0.0))
    q, v = step.X[:, :NJ], step.X[:, NJ:]
    ref = fb.prepare(q, v, stance=0)
    d = mujoco.MjData(sim.mj)
    qpos, _ = initial_state(sim, step)
    i = 60
    qpos[sim.qadr] = q[i]
    # the plan's pelvis attitude at sample i with the stance sole flat, then pitched forward by 0.05 rad
    fb_model, fb_data = fb.model, fb.data
    qq = np.zeros(fb_model.nq)
    qq[6] = 1.0
    qq[fb.idx_q] = q[i]
    pin.framesForwardKinematics(fb_model, fb_data, qq)
    oMb = fb_data.oMf[fb.soles[0]].inverse()
    tilt = pin.utils.rpyToMatrix(0.0, 0.05, 0.0)
    R = tilt @ oMb.rotation
    quat = pin.Quaternion(R)
    qpos[:3] = oMb.translation + [0, 0, 0.2]
    qpos[3:7] = [quat.w, quat.x, quat.y, quat.z]
    d.qpos[:] = qpos
    mujoco.mj_forward(sim.mj, d)
    g, w, _ = fb.measure(d, 0)
    e = np.cross(g, ref.g_ref[i])
    assert e[1] == pytest.approx(0.05, abs=0.005) and abs(e[0]) < 0.005  # measured: pitched forward by 0.05
    dq = fb.correction(d, ref, i, phase=0.5)
    # apply the stance correction to the plan's joints: the sole, seen from the pelvis, turns by +e
    qc = qq.copy()
    qc[fb.idx_q] = q[i] + dq

    def sole_rotations(config):  # (stance, swing) sole orientations in the pelvis frame
        pin.framesForwardKinematics(fb_model, fb_data, config)
        return [fb_data.oMf[f].rotation.copy() for f in fb.soles]

    (st0, sw0), (st1, sw1) = sole_rotations(qq), sole_rotations(qc)
    turn = pin.log3(st1 @ st0.T)
    expected = fb.gains.torso_kp * e + fb.gains.torso_kd * (w - ref.w_ref[i])
    assert turn[1] == pytest.approx(expected[1], abs=0.1 * abs(fb.gains.torso_kp * e[1]))
    assert turn[1] > 0.5 * fb.gains.torso_kp * 0.05  # the pelvis turns back (the sole forward in its frame)
    # the swing sole is turned the other way: level on the ground although the pelvis is tilted
    assert pin.log3(sw1 @ sw0.T)[1] == pytest.approx(-fb.gains.level_k * e[1], rel=0.1)


def test_the_fall_free_rate_interval_is_the_exact_binomial_one():
    for k, n in ((20, 20), (19, 20), (2, 5), (0, 10)):
        lo, hi = binomial_interval(k, n)
        assert 0.0 <= lo <= k / n <= hi <= 1.0

        def tail_ge(p):  # P(X >= k)
            return sum(math.comb(n, i) * p ** i * (1 - p) ** (n - i) for i in range(k, n + 1))

        def tail_le(p):  # P(X <= k)
            return sum(math.comb(n, i) * p ** i * (1 - p) ** (n - i) for i in range(0, k + 1))

        if k > 0:
            assert tail_ge(lo) == pytest.approx(0.025, abs=1e-6)
        else:
            assert lo == 0.0
        if k < n:
            assert tail_le(hi) == pytest.approx(0.025, abs=1e-6)
        else:
            assert hi == 1.0 and lo == pytest.approx(0.025 ** (1 / n), abs=1e-6)
    rows = [{"fell": f, "steps_completed": 1, "tracking_p95_rad": 0.0, "cop_outside_margin": 0.0, "cop_at_edge": 0.0,
             "cop_excursion_m": 0.0, "speed_ratio": 1.0, "torque_saturated": 0.0} for f in (False, True, False)]
    assert summarise(rows)["no_fall_interval_95"] == binomial_interval(2, 3)


def test_the_ankle_controller_makes_the_stance_ankle_torque_follow_the_plan(centre):
    """Foot damping control alone (no capture-point term): the measured stance-ankle torques stay
    closer to the plan's than under the stiff joint servo, and the CoP leaves the sole's edge."""
    from gtl_pipeline.simulation.walk import _mirrored

    step, sim = centre

    def ankle_error(log):
        q, v, u = _mirrored(step, odd=False)
        L = len(u)
        err = []
        for k in range(log.steps_completed):
            sel = (log.step_index == k) & (log.t - log.step_start[k] > 0.1 * step.T)
            s = (log.t[sel] - log.step_start[k]) / step.T * (L - 1)
            uk = _mirrored(step, odd=bool(k % 2))[2]
            j = [4, 5] if k % 2 == 0 else [10, 11]
            plan = np.stack([np.interp(s, np.arange(L), uk[:, c]) for c in j], axis=1)
            err.append(np.abs(log.torque[sel][:, j] - plan))
        return float(np.mean(np.concatenate(err)))

    joint = simulate_walk(sim, [step] * 4)
    ankle = simulate_walk(sim, [step] * 4, balance=BalanceFeedback(sim, BalanceGains.off().with_(ankle_d=240.0)))
    assert not ankle.fell
    assert ankle_error(ankle) < 0.7 * ankle_error(joint)
    assert walk_metrics(ankle)["cop_at_edge"] <= walk_metrics(joint)["cop_at_edge"]


def test_a_phase_blend_starts_on_the_previous_tasks_step_and_ends_on_the_new_plan(centre):
    from gtl_pipeline.simulation.walk import _phase_blend

    step, _ = centre
    q, v, u = step.X[:, :12], step.X[:, 12:], step.U
    dt = 1e-3
    same, _, _, _ = _phase_blend((q, v, u, step.T), (q, v, u, step.T), dt, 0.4)
    assert len(same) == int(np.ceil(step.T / dt - 1e-9))  # the same task: the plan itself, at its own rate
    slow = (q + 0.05, v / 1.5, u, 1.5 * step.T)  # another task's step: offset joints, 1.5x slower
    qb, vb, ub, s = _phase_blend(slow, (q, v, u, step.T), dt, 0.4)
    np.testing.assert_allclose(qb[0], q[0] + 0.05)  # starts where the previous task's next step starts
    np.testing.assert_allclose(qb[-1], q[-1], atol=2e-3)  # ends on the new plan
    assert step.T < len(qb) * dt < 1.5 * step.T  # the phase rate moves from 1/T_old to 1/T_new
    # the velocity reference is the time derivative of the position reference
    np.testing.assert_allclose(np.diff(qb, axis=0) / dt, 0.5 * (vb[1:] + vb[:-1]), atol=0.05)
