"""Pinocchio re-check of walking steps, on a synthetic step built by IK (independent of the solver)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from gtl_pipeline.robots import load_talos_legs, mirror_joints
from gtl_pipeline.problems.talos_walk.validator import WalkingTolerances, morphology, stance_dynamics, validate_walking_trajectory
from gtl_pipeline.robots.legs_model import ModelCache
from tests.walking_reference import walking_reference
from gtl_pipeline.problems.talos_walk.validator import plastic_impact

# The synthetic step is not periodic (its COM stays over the stance foot): periodicity is tested apart.
TOL = WalkingTolerances(periodicity=None)


@pytest.fixture(scope="module")
def cache():
    return ModelCache()


@pytest.fixture(scope="module")
def ref(cache):
    return walking_reference(cache.get(), L_T=41, T=0.8, step_length=0.1, step_width=0.17, clearance=0.05)


def test_consistent_stored_step_passes(cache, ref):
    rep = validate_walking_trajectory(cache, ref.tau, ref.X, ref.T, ref.U, ref.extras, tol=TOL)
    assert rep.passed, rep.summary()
    # every check ran, the stored-only ones included
    for name in ("inverse_dynamics_joints", "inverse_dynamics_base_force", "inverse_dynamics_base_moment",
                 "stance_foot_drift", "stance_foot_velocity", "cop", "friction",
                 "normal_force", "torque_limit", "landing_position", "initial_foot_position", "clearance",
                 "duration", "velocity_consistency", "joint_position_limit", "joint_velocity_limit"):
        assert name in rep.violations
    # the FD acceleration scheme is O(h^2): well under the tolerance, not zero
    for name in ("inverse_dynamics_joints", "inverse_dynamics_base_force", "inverse_dynamics_base_moment"):
        assert 0 < rep.violations[name] < 0.2 * getattr(TOL, name)
    assert rep.details["min_normal_force"] > 800  # ~ m g of a 90 kg robot
    assert rep.to_dict()["passed"] is True


def test_prediction_only_passes_and_skips_stored_checks(cache, ref):
    rep = validate_walking_trajectory(cache, ref.tau, ref.X, ref.T, tol=TOL)
    assert rep.passed, rep.summary()
    assert not any(k.startswith("inverse_dynamics") for k in rep.violations)
    assert "stance_foot_drift" not in rep.violations


def test_implied_wrench_matches_pinocchio_contact_dynamics(cache, ref):
    """Independent check of the 18x18 split: forward dynamics with the implied torques and a rigid
    6D contact must reproduce the accelerations and the wrench."""
    wm = cache.get()
    sd = stance_dynamics(wm, ref.X, ref.T)
    for k in (0, 13, 40):
        tau_full = np.zeros(wm.model.nv)
        tau_full[wm.idx_v] = sd.tau[k]
        pin.forwardKinematics(wm.model, wm.data, sd.q[k], sd.v[k], np.zeros(wm.model.nv))
        drift = pin.getFrameAcceleration(wm.model, wm.data, wm.left, pin.LOCAL).vector
        J = pin.computeFrameJacobian(wm.model, wm.data, sd.q[k], wm.left, pin.LOCAL)
        ddq = pin.forwardDynamics(wm.model, wm.data, sd.q[k], sd.v[k], tau_full, J, drift)
        np.testing.assert_allclose(ddq, sd.a[k], atol=1e-7)
        np.testing.assert_allclose(wm.data.lambda_c, sd.wrench[k], atol=1e-6)
    # and the stored (accurate-acceleration) torques agree with the implied ones up to the FD error
    assert np.max(np.abs(sd.tau - ref.U)) < 1.0


def _failed(rep):
    assert not rep.passed
    return rep.failed_checks


def test_torque_off_by_10Nm_fails(cache, ref):
    U = ref.U.copy()
    U[:, 3] += 10.0  # left knee
    rep = validate_walking_trajectory(cache, ref.tau, ref.X, ref.T, U, ref.extras, tol=TOL)
    assert _failed(rep) == ["inverse_dynamics_joints"]
    assert rep.violations["inverse_dynamics_joints"] == pytest.approx(10.0, abs=0.5)


def test_wrench_off_fails(cache, ref):
    ex = dict(ref.extras, stance_wrench=ref.extras["stance_wrench"] + np.array([0, 0, 80.0, 0, 0, 0]))
    rep = validate_walking_trajectory(cache, ref.tau, ref.X, ref.T, ref.U, ex, tol=TOL)
    assert "inverse_dynamics_base_force" in _failed(rep)
    assert rep.violations["inverse_dynamics_base_force"] == pytest.approx(80.0, rel=0.05)


def test_stance_foot_drift_fails(cache, ref):
    bq = ref.extras["base_q"].copy()
    bq[:, 0] += np.linspace(0.0, 0.01, len(bq))  # the base slides 1 cm: the stance foot with it
    rep = validate_walking_trajectory(cache, ref.tau, ref.X, ref.T, ref.U, dict(ref.extras, base_q=bq), tol=TOL)
    assert "stance_foot_drift" in _failed(rep)
    assert rep.violations["stance_foot_drift"] == pytest.approx(0.01, rel=1e-6)
    assert rep.violations["stance_foot_rotation"] < 1e-9


def test_stance_foot_velocity_fails(cache, ref):
    bv = ref.extras["base_v"].copy()
    bv[:, 0] += 0.05
    rep = validate_walking_trajectory(cache, ref.tau, ref.X, ref.T, ref.U, dict(ref.extras, base_v=bv), tol=TOL)
    assert _failed(rep) == ["stance_foot_velocity"]


def test_cop_outside_the_sole_fails(cache, ref):
    X = ref.X.copy()
    X[:, 4] -= 0.3  # left ankle pitch: the whole robot leans ~17 degrees forward over the stance foot
    rep = validate_walking_trajectory(cache, ref.tau, X, ref.T, tol=TOL)
    assert "cop" in _failed(rep)
    assert rep.details["max_cop_x"] > 0.2
    assert rep.violations["normal_force"] == 0.0


def test_pulling_on_the_ground_fails(cache, ref):
    X = ref.X.copy()
    wm = cache.get()
    # a fast vertical bounce of the whole body: the knee accelerates the pelvis downwards at > g
    t = np.linspace(0, ref.T, len(X))
    w = 2 * np.pi * 6
    X[:, 3] += 0.15 * np.sin(w * t)
    X[:, 15] += 0.15 * w * np.cos(w * t)
    rep = validate_walking_trajectory(cache, ref.tau, X, ref.T, tol=TOL)
    assert "normal_force" in _failed(rep)
    assert wm.mass == pytest.approx(90.27, abs=0.01)


def test_swing_foot_task_checks(cache, ref):
    tau = dict(ref.tau, step_length=0.12, clearance=0.08, T_max=0.7)
    rep = validate_walking_trajectory(cache, tau, ref.X, ref.T, tol=TOL)
    failed = _failed(rep)
    assert {"landing_position", "initial_foot_position", "clearance", "duration"} <= set(failed)
    assert rep.violations["landing_position"] == pytest.approx(0.02, abs=1e-6)
    assert rep.violations["clearance"] == pytest.approx(0.03, abs=1e-4)
    assert rep.violations["duration"] == pytest.approx(0.1)


def test_joint_limit_and_velocity_consistency(cache, ref):
    X = ref.X.copy()
    X[:, 12:] *= 1.3  # velocities no longer match the positions
    rep = validate_walking_trajectory(cache, ref.tau, X, ref.T, tol=TOL)
    assert "velocity_consistency" in _failed(rep)
    X = ref.X.copy()
    X[:, 9] = -0.05  # right knee beyond its lower limit (0)
    rep = validate_walking_trajectory(cache, ref.tau, X, ref.T, tol=TOL)
    assert "joint_position_limit" in _failed(rep)
    assert rep.violations["joint_position_limit"] == pytest.approx(0.05)


def test_torque_limit(cache, ref):
    tol = dataclasses.replace(TOL, limit_scale=0.3)  # 30% of the URDF effort limits
    rep = validate_walking_trajectory(cache, ref.tau, ref.X, ref.T, ref.U, ref.extras, tol=tol)
    assert "torque_limit" in _failed(rep)


def test_periodicity_through_the_mirror_map(cache, ref):
    rep = validate_walking_trajectory(cache, ref.tau, ref.X, ref.T)  # default tolerances check it
    expected = np.max(np.abs(mirror_joints(ref.X[-1, :12]) - ref.X[0, :12]))
    assert rep.violations["periodicity"] == pytest.approx(expected)
    assert "periodicity" in rep.failed_checks


def test_non_finite_prediction_fails(cache, ref):
    X = ref.X.copy()
    X[3, 2] = np.nan
    rep = validate_walking_trajectory(cache, ref.tau, X, ref.T, tol=TOL)
    assert rep.failed_checks == ["finite"]


def test_model_cache_per_morphology():
    calls = []

    def loader(**kw):
        calls.append(kw)
        return load_talos_legs(**kw)

    c = ModelCache(loader)
    a = c.get(**morphology({"thigh_scale": 1.0, "step_length": 0.1}))
    assert c.get(**morphology({"thigh_scale": 1.0, "step_length": 0.2})) is a
    b = c.get(**morphology({"thigh_scale": 1.1, "payload_mass": 5.0}))
    assert b is not a and len(c) == 2 and len(calls) == 2
    assert calls[1] == {"thigh_scale": 1.1, "shank_scale": 1.0, "payload_kg": 5.0}
    assert b.mass == pytest.approx(a.mass + 5.0)


def test_scaled_morphology_changes_the_verdict(cache, ref):
    """The checks use the task's morphology: the default-size step does not land on target with
    longer thighs."""
    tau = dict(ref.tau, thigh_scale=1.1)
    rep = validate_walking_trajectory(cache, tau, ref.X, ref.T, tol=TOL)
    assert "landing_position" in rep.failed_checks


def test_plastic_impact(cache, ref):
    """The post-impact velocity stops the right sole, the impulse acts through it only and the impact
    dissipates energy (the M-metric projection of v- onto J_R v = 0)."""
    wm = cache.get()
    sd = stance_dynamics(wm, ref.X, ref.T)
    # a landing with some downward velocity: add a vertical base velocity to the last state
    q, vm = sd.q[-1], sd.v[-1].copy()
    vm[2] -= 0.3
    vp, lam = plastic_impact(wm, q, vm)
    M = pin.crba(wm.model, wm.data, q)
    M = np.triu(M) + np.triu(M, 1).T
    J = pin.computeFrameJacobian(wm.model, wm.data, q, wm.right, pin.LOCAL)
    np.testing.assert_allclose(J @ vp, 0.0, atol=1e-10)
    np.testing.assert_allclose(M @ (vp - vm), J.T @ lam, atol=1e-9)
    assert vp @ M @ vp < vm @ M @ vm
    assert lam[2] > 0


def test_impact_periodicity_check(cache, ref):
    wm = cache.get()
    sd = stance_dynamics(wm, ref.X, ref.T)
    vp, _ = plastic_impact(wm, sd.q[-1], sd.v[-1])
    tol = dataclasses.replace(TOL, periodicity=1e-3)
    rep = validate_walking_trajectory(cache, ref.tau, ref.X, ref.T, tol=tol)
    expected = np.max(np.abs(mirror_joints(vp[wm.idx_v]) - ref.X[0, 12:]))
    assert rep.violations["impact_periodicity"] == pytest.approx(expected, rel=1e-9)
    X = ref.X.copy()
    X[0, 12:] = mirror_joints(vp[wm.idx_v])  # the start velocity is the mirrored post-impact one
    rep = validate_walking_trajectory(cache, ref.tau, X, ref.T, tol=tol)
    assert rep.violations["impact_periodicity"] < 1e-6


@pytest.mark.slow
def test_real_solved_step_passes_and_perturbations_fail(cache):
    """End to end: a step solved by the CasADi transcription passes the Pinocchio re-check (stored and
    as a prediction), every kinematic task condition holds to ~1e-9, and a 10 N m torque error fails."""
    from gtl_pipeline.problems.talos_walk import TalosWalkProblem

    prob = TalosWalkProblem({"name": "talos_walk", "L_T": 60})
    tau = np.array([0.5 * (lo + hi) for lo, hi in zip(prob.task_space.low, prob.task_space.high)])
    res = prob.build().solve(tau)
    assert res.outcome == "solved", res.status
    tau_d = dict(zip(prob.task_space.names, tau))
    tol = {"friction_mu": prob.opts["friction_mu"]}
    rep = validate_walking_trajectory(cache, tau_d, res.X, res.T, res.U, res.extras, tol=tol)
    assert rep.passed, rep.summary()
    for name in ("stance_foot_drift", "landing_position", "initial_foot_position", "periodicity",
                 "impact_periodicity"):
        assert rep.violations[name] < 1e-6, name
    assert validate_walking_trajectory(cache, tau_d, res.X, res.T, tol=tol).passed
    U = res.U.copy()
    U[:, 10] -= 10.0
    rep = validate_walking_trajectory(cache, tau_d, res.X, res.T, U, res.extras, tol=tol)
    assert rep.failed_checks == ["inverse_dynamics_joints"]


# ---------------------------------------------------------------------------------------------
# The checks added with the 16-parameter problem: each perturbation must fail its check.
# ---------------------------------------------------------------------------------------------

def _gait_tau(ref, **changes):
    """The synthetic step's task with its own gait features (robot morphology kept)."""
    t = {k: v for k, v in ref.tau.items() if k not in ("T_min", "T_max")}
    return {**t, **ref.gait, **changes}


def _bump(n, lo=0.2, hi=0.8):
    """A smooth bump on [lo, hi] of the step, 1 at its middle, 0 (with zero slope) outside."""
    s = np.linspace(0, 1, n)
    x = np.clip((s - lo) / (hi - lo), 0, 1)
    return np.sin(np.pi * x) ** 2


def _with_bump(ref, joint, amp):
    """X with a smooth bump added to one joint's position and the matching velocity."""
    X = ref.X.copy()
    b = amp * _bump(len(X))
    X[:, joint] += b
    X[:, 12 + joint] += np.gradient(b, ref.t)
    return X


def test_gait_features_pass_with_their_own_values(cache, ref):
    rep = validate_walking_trajectory(cache, _gait_tau(ref), ref.X, ref.T, ref.U, ref.extras, tol=TOL)
    assert rep.passed, rep.summary()
    for name in ("stance_knee", "pelvis_tilt", "pelvis_yaw", "foot_separation", "landing_speed",
                 "landing_angular_speed", "yaw_torque", "touchdown_speed", "pelvic_rotation", "pelvis_height",
                 "trunk_pitch", "pelvis_sway", "duration", "clearance", "swing_foot_penetration"):
        assert name in rep.violations, name


@pytest.mark.parametrize("change, check, amount", [
    # the touchdown speed is an upper bound on the landing's downward normal speed: the reference lands
    # at rest, so only a bound below zero (a required upward speed of 5 cm/s) fails it
    ({"touchdown_speed": -0.05}, "touchdown_speed", 0.05),
    ({"pelvic_rotation": 0.04}, "pelvic_rotation", np.sin(0.04)),
    ({"trunk_pitch": 0.05}, "trunk_pitch", np.sin(0.05)),
    ({"duration": 0.7}, "duration", 0.1),
])
def test_gait_feature_mismatch_fails(cache, ref, change, check, amount):
    rep = validate_walking_trajectory(cache, _gait_tau(ref, **change), ref.X, ref.T, tol=TOL)
    assert check in rep.failed_checks
    assert rep.violations[check] == pytest.approx(amount, rel=1e-3, abs=1e-6)


def test_touchdown_speed_is_an_upper_bound(cache, ref):
    rep = validate_walking_trajectory(cache, _gait_tau(ref, touchdown_speed=0.05), ref.X, ref.T, tol=TOL)
    assert rep.violations["touchdown_speed"] == 0.0  # landing slower than the bound: allowed


def test_pelvis_height_and_sway_mismatch_fail(cache, ref):
    t = _gait_tau(ref)
    rep = validate_walking_trajectory(cache, dict(t, pelvis_height=t["pelvis_height"] - 0.01,
                                                  pelvis_sway=t["pelvis_sway"] + 0.05), ref.X, ref.T, tol=TOL)
    straight = 0.27105 + 0.38 + 0.325 + 0.107
    assert rep.violations["pelvis_height"] == pytest.approx(0.01 * straight, rel=1e-6)
    assert rep.violations["pelvis_sway"] == pytest.approx(0.05 * t["step_width"], rel=1e-6)
    assert {"pelvis_height", "pelvis_sway"} <= set(rep.failed_checks)


def test_stairs_and_apex_timing_change_the_swing_checks(cache, ref):
    # the flat synthetic step is not a stair step: its footprints are 4 cm off, the terrain line too
    rep = validate_walking_trajectory(cache, _gait_tau(ref, step_height=0.04), ref.X, ref.T, tol=TOL)
    assert {"landing_position", "initial_foot_position"} <= set(rep.failed_checks)
    assert rep.violations["landing_position"] == pytest.approx(0.04, abs=1e-6)
    # an early apex: the profile c (4 w (1 - w))^2 peaks at 30% of the step, where the foot is lower
    rep = validate_walking_trajectory(cache, _gait_tau(ref, apex_timing=0.3), ref.X, ref.T, tol=TOL)
    assert "clearance" in rep.failed_checks and rep.violations["clearance"] > 0.01


def test_foot_separation_fails_between_knots(cache, ref):
    X = _with_bump(ref, 7, 0.12)  # right hip roll: the swing foot swings in towards the stance foot
    rep = validate_walking_trajectory(cache, _gait_tau(ref), X, ref.T, tol=TOL)
    assert "foot_separation" in rep.failed_checks
    assert rep.details["max_swing_y"] > -0.14


def test_pelvis_tilt_and_yaw_fail(cache, ref):
    rep = validate_walking_trajectory(cache, _gait_tau(ref), _with_bump(ref, 5, 0.35), ref.T, tol=TOL)
    assert "pelvis_tilt" in rep.failed_checks  # stance ankle roll: the pelvis rolls 0.35 rad
    rep = validate_walking_trajectory(cache, _gait_tau(ref), _with_bump(ref, 0, 0.35), ref.T, tol=TOL)
    assert "pelvis_yaw" in rep.failed_checks  # stance hip yaw: the pelvis turns 0.35 rad
    assert rep.violations["pelvis_yaw"] == pytest.approx(0.05, abs=2e-3)


def test_stance_knee_bound_fails(cache, ref):
    X = ref.X.copy()
    X[:, 3] = 0.15  # straight stance knee (the joint limit is 0, the NLP's bound 0.2)
    X[:, 15] = 0.0
    rep = validate_walking_trajectory(cache, _gait_tau(ref), X, ref.T, tol=TOL)
    assert "stance_knee" in rep.failed_checks
    assert rep.violations["stance_knee"] == pytest.approx(0.05)
    assert rep.violations["joint_position_limit"] == 0.0


def test_landing_speed_fails(cache, ref):
    X = ref.X.copy()
    X[-1, 12:] = X[-2, 12:]
    X[-1, 18:24] += 3.0  # the swing leg still moving at touchdown
    rep = validate_walking_trajectory(cache, _gait_tau(ref), X, ref.T, tol=TOL)
    assert {"landing_speed", "landing_angular_speed", "touchdown_speed"} <= set(rep.failed_checks)


def test_yaw_torque_and_friction_cone_fail(cache, ref):
    Fs = ref.extras["stance_wrench"].copy()
    Fs[:, 5] += 30.0  # 30 N m about the sole normal: beyond 0.02 m * ~900 N
    rep = validate_walking_trajectory(cache, _gait_tau(ref), ref.X, ref.T, extras=dict(ref.extras, stance_wrench=Fs), tol=TOL)
    assert "yaw_torque" in rep.failed_checks
    # the physical cone: f_x = f_y = 0.6 f_z passes the pyramid of the 'smooth' NLP but not the cone
    Fs = ref.extras["stance_wrench"].copy()
    Fs[:, 0] = Fs[:, 1] = 0.6 * Fs[:, 2]
    tol = dataclasses.replace(TOL, friction_mu=0.7)
    rep = validate_walking_trajectory(cache, _gait_tau(ref), ref.X, ref.T, extras=dict(ref.extras, stance_wrench=Fs), tol=tol)
    assert rep.violations["friction"] == pytest.approx(((0.6 * np.sqrt(2)) - 0.7) * Fs[:, 2].max(), rel=1e-6)


def test_tolerances_follow_the_problem_variant():
    from gtl_pipeline.problems.talos_walk.validator import VALIDATOR

    energy = VALIDATOR.tolerances({"name": "talos_walk"})
    smooth = VALIDATOR.tolerances({"name": "talos_walk", "variant": "smooth"})
    assert energy.yaw_torque_mu == 0.02 and smooth.yaw_torque_mu is None
    assert energy.max_landing_speed == 1.0 and smooth.max_landing_speed == 0.3
    assert VALIDATOR.tolerances({"name": "talos_walk", "knee_min": 0.3}).knee_min == 0.3
