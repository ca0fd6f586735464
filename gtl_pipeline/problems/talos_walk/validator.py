"""Independent Pinocchio re-check of a Talos walking step (stored solution or network prediction).

Conventions (see ``problem.py`` next to this file): ``X [L_T, 24]`` = 12 leg joint positions
then 12 joint velocities (``LEG_JOINT_NAMES`` order) at the uniform times ``t_k = k T / (L_T - 1)``;
single support on the LEFT foot, flat and fixed, world frame = left sole frame at the origin; the
right foot lifts from ``(-step_length, -step_width, 0)`` and lands flat at ``(+step_length,
-step_width, 0)``. ``U [L_T, 12]`` joint torques; extras ``base_q [L_T, 7]`` (xyz + quaternion xyzw,
Pinocchio's free-flyer configuration), ``base_v [L_T, 6]`` (Pinocchio's free-flyer velocity: linear,
angular, in the base frame), ``stance_wrench [L_T, 6]`` (force, torque about the left sole origin, in
the left sole frame, applied by the ground on the robot).

Nothing here uses the CasADi transcription: the whole-body quantities are re-derived from the joint
samples with Pinocchio.

Derivative scheme (documented contract of this module)
------------------------------------------------------
* Base pose: forward kinematics with the base at identity gives ``base_M_sole(q)``; the stance sole
  is at the world origin, so ``world_M_base = base_M_sole^-1``.
* Base velocity: ``J_sole(q) [v_b; v_j] = 0`` with the 6x18 LOCAL sole Jacobian, i.e.
  ``v_b = -J_b^-1 J_j v_j`` (``J_b`` is the 6x6 base block, always invertible).
* Joint accelerations: second-order finite differences of the joint *velocity* samples,
  ``a_k = (v_{k+1} - v_{k-1}) / 2h`` inside and the second-order one-sided formulas
  ``(-3 v_0 + 4 v_1 - v_2) / 2h`` / ``(3 v_N - 4 v_{N-1} + v_{N-2}) / 2h`` at the ends
  (``numpy.gradient(..., edge_order=2)``), ``h = T / (L_T - 1)``. The error is O(h^2) for a smooth
  trajectory. A trapezoidal solution's samples are not smooth at the knots (v piecewise linear) and
  its stored U / wrench are linear between knot values: they disagree with the samples' dynamics
  by O(h) between knots, which sets the inverse-dynamics tolerances (see WalkingTolerances).
* Impact (checked with ``periodicity``): plastic 6D impact of the right sole,
  ``[M -J_R^T; J_R 0] [v+; Lambda] = [M v-; 0]``, then ``mirror(v+) = v(0)``.
* Base acceleration: the stance sole does not accelerate, ``J a + dJ v = 0`` (``dJ v`` is the sole's
  spatial acceleration drift at zero joint acceleration; the sole's velocity is zero so spatial and
  classical accelerations coincide): ``a_b = -J_b^-1 (J_j a_j + dJ v)``.
* Implied torques and stance wrench: ``rnea(q, v, a) = M a + h`` and the square 18x18 system
  ``[S^T  J^T] [tau; f] = M a + h`` (``S^T = [0; I_12]``).
* Kinematic consistency of the samples: the trapezoidal defect
  ``(q_{k+1} - q_k) / h - (v_k + v_{k+1}) / 2`` (rad/s), O(h^2) for any smooth trajectory.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np
import pinocchio as pin

from gtl_pipeline.robots import GRAVITY, SOLE_HALF_LENGTH, SOLE_HALF_WIDTH, mirror_joints
from gtl_pipeline.robots.talos import ANKLE_HEIGHT, HIP_OFFSET, SHANK_LENGTH, THIGH_LENGTH
from gtl_pipeline.robots.legs_model import N_JOINTS, ModelCache, WalkingModel, base_pose_from_stance
from gtl_pipeline.validation.base import Validator
from gtl_pipeline.validation.report import Tolerances, ValidationReport

from .morphology import morphology
from .profile import swing_profile


@dataclass(frozen=True)
class WalkingTolerances(Tolerances):
    kind = "walking"
    """Physical thresholds and the tolerance of every named check (SI units).

    Physical thresholds: ``friction_mu``, ``min_normal_force`` [N], ``cop_margin`` [m] (the CoP must
    stay ``cop_margin`` inside the sole edges), ``sole_half_length`` / ``sole_half_width`` (None ->
    the robot package's SOLE_HALF_*), ``limit_scale`` (fraction of the URDF velocity/torque limits
    that is allowed, 1.0 = the URDF values).
    Tolerances: one per violation name in the report.
    """

    # physical thresholds
    friction_mu: float = 0.7
    min_normal_force: float = 10.0
    cop_margin: float = 0.0
    sole_half_length: float | None = None
    sole_half_width: float | None = None
    limit_scale: float = 1.0
    # modelling bounds of the NLP, checked as they are (taken from the problem config by
    # WalkingValidator.tolerances; None: not checked)
    yaw_torque_mu: float | None = 0.02          # m, |t_z| <= yaw_torque_mu f_z (stance wrench and impulse)
    knee_min: float | None = 0.2                 # rad, stance (left) knee lower bound
    max_pelvis_tilt: float | None = 0.3          # rad, pelvis z axis from the vertical (gravity)
    max_pelvis_yaw: float | None = 0.3           # rad, |asin R[1,0]|
    max_pelvis_roll: float | None = None         # rad, |asin| of the pelvis z axis's lateral component
    min_foot_separation: float | None = 0.14     # m, swing sole centre at y <= -min_foot_separation
    max_landing_speed: float | None = 1.0        # m/s per axis, swing sole before impact
    max_landing_angular_speed: float | None = 3.0  # rad/s per axis
    min_impulse: float = 0.0                     # N s, normal impact impulse
    apex_warp: str = "power"                     # the clearance profile's time warp (profile.swing_profile)
    # tolerances, one per check (the names of the report entries)
    # inverse-dynamics residual r = M a + h - S^T U - J^T f (stored solutions only), by row group.
    # A trapezoidal solution's samples (v piecewise linear, U and f linear between knots) carry an
    # O(h) mismatch (sigma - 1/2)(a_{k+1} - a_k) between knots: measured on 20-knot Talos steps up to
    # 2.3 N m (joints), 23 N (base force, 2.5 % of the weight), 5.6 N m (base moment).
    inverse_dynamics_joints: float = 5.0         # N m, joint rows
    inverse_dynamics_base_force: float = 50.0    # N, base linear rows (pelvis frame)
    inverse_dynamics_base_moment: float = 15.0   # N m, base angular rows (pelvis frame)
    velocity_consistency: float = 0.05       # rad/s, trapezoidal defect between q and v samples
    stance_foot_drift: float = 2e-3          # m, left sole position error given base_q (stored only)
    stance_foot_rotation: float = 2e-3       # rad, left sole orientation error given base_q
    stance_foot_velocity: float = 1e-2       # m/s (and rad/s), |J_sole v| given base_v (stored only)
    normal_force: float = 1.0                # N below min_normal_force
    friction: float = 1.0                    # N outside the friction pyramid
    cop: float = 2e-3                        # m outside the (shrunk) sole
    joint_position_limit: float = 1e-4       # rad
    joint_velocity_limit: float = 1e-3       # rad/s
    torque_limit: float = 1.0                # N m (implied torques carry the O(h^2) scheme error)
    landing_position: float = 2e-3           # m, right sole at T vs (+step_length, -step_width, 0)
    landing_orientation: float = 5e-3        # rad, right sole at T vs flat, yaw 0
    initial_foot_position: float = 2e-3      # m, right sole at 0 vs (-step_length, -step_width, 0)
    initial_foot_orientation: float = 5e-3   # rad
    clearance: float = 2e-3                  # m below the required mid-step height
    swing_foot_penetration: float = 2e-3     # m, lowest right-sole corner below the ground
    duration: float = 1e-6                   # s outside [T_min, T_max] / away from the task's duration
    yaw_torque: float = 2.0                  # N m beyond yaw_torque_mu * f_z (~0.2 % of f_z)
    stance_knee: float = 1e-3                # rad below knee_min
    pelvis_tilt: float = 1e-3                # rad beyond max_pelvis_tilt
    pelvis_yaw: float = 1e-3                 # rad beyond max_pelvis_yaw
    pelvis_roll: float = 1e-3                # rad beyond max_pelvis_roll
    foot_separation: float = 1e-3            # m, swing sole centre closer than min_foot_separation
    landing_speed: float = 1e-2              # m/s beyond max_landing_speed (per axis)
    landing_angular_speed: float = 1e-2      # rad/s beyond max_landing_angular_speed
    # gait features of the 16-parameter task (checked when the task names them); the means are
    # trapezoid means over the samples, the NLP's over the knots: they differ by O(h^2)
    touchdown_speed: float = 1e-2            # m/s, sole normal speed before impact vs the task's
    pelvic_rotation: float = 2e-3            # rad, pelvis yaw at touchdown vs the task's
    pelvis_height: float = 3e-3              # m, mean pelvis height vs the task's
    trunk_pitch: float = 3e-3                # rad (as sin), mean trunk pitch vs the task's
    pelvis_sway: float = 3e-3                # m, mean lateral pelvis position vs the task's
    impulse_cop: float = 2e-3                # m, impulse CoP outside the (shrunk) sole
    impulse_yaw: float = 1e-3                # N s m beyond yaw_torque_mu * Lambda_z
    periodicity: float | None = 1e-3         # rad, |mirror(q(T)) - q(0)| (None: not checked)
    # plastic impact of the right sole at T (M (v+ - v-) = J_R^T Lambda, J_R v+ = 0), then the mirror
    # map: |mirror(v+) - v(0)| (rad/s), the impulse in the friction pyramid (N s), and the trailing
    # (right) sole's corners not moving down at t = 0 (m/s). Checked when periodicity is not None.
    impact_periodicity: float = 5e-3
    impact_impulse: float = 1e-3
    trailing_foot_lift: float = 1e-3


# --------------------------------------------------------------------------------------------------
# Whole-body reconstruction from the joint samples
# --------------------------------------------------------------------------------------------------

@dataclass
class StanceDynamics:
    """Everything implied by the joint samples with the left sole fixed at the origin."""

    t: np.ndarray          # [L_T]
    q: np.ndarray          # [L_T, 19] full configurations (base from FK)
    v: np.ndarray          # [L_T, 18]
    a: np.ndarray          # [L_T, 18]
    tau: np.ndarray        # [L_T, 12] implied joint torques
    wrench: np.ndarray     # [L_T, 6] implied stance wrench (left sole frame)
    rnea: np.ndarray       # [L_T, 18] M a + h
    jac: np.ndarray        # [L_T, 6, 18] LOCAL left sole Jacobian


def stance_dynamics(wm: WalkingModel, X: np.ndarray, T: float) -> StanceDynamics:
    """Reconstruct base motion, accelerations, implied torques and wrench (see the module doc)."""
    model, data = wm.model, wm.data
    X = np.asarray(X, dtype=float)
    L = X.shape[0]
    if X.ndim != 2 or X.shape[1] != 2 * N_JOINTS or L < 3:
        raise ValueError(f"X must be [L_T >= 3, 24], got {X.shape}")
    h = float(T) / (L - 1)
    qj, vj = X[:, :N_JOINTS], X[:, N_JOINTS:]
    aj = np.gradient(vj, h, axis=0, edge_order=2)
    nv = model.nv
    Q = np.zeros((L, model.nq))
    V = np.zeros((L, nv))
    A = np.zeros((L, nv))
    TAU = np.zeros((L, N_JOINTS))
    F = np.zeros((L, 6))
    R = np.zeros((L, nv))
    JJ = np.zeros((L, 6, nv))
    ST = np.zeros((nv, N_JOINTS))
    ST[wm.idx_v, np.arange(N_JOINTS)] = 1.0
    for k in range(L):
        q = wm.full_q(base_pose_from_stance(wm, qj[k]), qj[k])
        J = pin.computeFrameJacobian(model, data, q, wm.left, pin.LOCAL)
        Jb, Jj = J[:, :6], J[:, wm.idx_v]
        v = wm.full_v(-np.linalg.solve(Jb, Jj @ vj[k]), vj[k])
        pin.forwardKinematics(model, data, q, v, np.zeros(nv))
        drift = pin.getFrameAcceleration(model, data, wm.left, pin.LOCAL).vector
        a = wm.full_v(-np.linalg.solve(Jb, Jj @ aj[k] + drift), aj[k])
        rhs = pin.rnea(model, data, q, v, a).copy()
        sol = np.linalg.solve(np.hstack([ST, J.T]), rhs)
        Q[k], V[k], A[k], R[k], JJ[k] = q, v, a, rhs, J
        TAU[k], F[k] = sol[:N_JOINTS], sol[N_JOINTS:]
    t = np.linspace(0.0, float(T), L)
    return StanceDynamics(t=t, q=Q, v=V, a=A, tau=TAU, wrench=F, rnea=R, jac=JJ)


def frame_placements(wm: WalkingModel, Q: np.ndarray, frame: int) -> list[pin.SE3]:
    out = []
    for q in Q:
        pin.framesForwardKinematics(wm.model, wm.data, q)
        out.append(wm.data.oMf[frame].copy())
    return out


def sole_corners(M: pin.SE3, half_length: float, half_width: float) -> np.ndarray:
    c = np.array([[sx * half_length, sy * half_width, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
    return (M.rotation @ c.T).T + M.translation


def wrench_checks(F: np.ndarray, tol: WalkingTolerances, hl: float, hw: float) -> tuple[dict, dict]:
    """Normal force, friction cone, CoP and yaw-torque violations of stance wrenches [n, 6] (sole frame).

    The friction check is the physical cone sqrt(f_x^2 + f_y^2) <= mu f_z (the NLP imposes the
    inscribed pyramid, or the circumscribed one in the 'smooth' variant)."""
    fz = F[:, 2]
    normal = max(0.0, float(tol.min_normal_force - fz.min()))
    fric = float(np.max(np.hypot(F[:, 0], F[:, 1]) - tol.friction_mu * fz))
    safe = np.where(fz > 1e-9, fz, np.nan)
    cop_x = -F[:, 4] / safe
    cop_y = F[:, 3] / safe
    cx = np.nanmax(np.abs(cop_x)) if np.any(np.isfinite(cop_x)) else math.inf
    cy = np.nanmax(np.abs(cop_y)) if np.any(np.isfinite(cop_y)) else math.inf
    if np.any(~np.isfinite(safe)):
        cx = cy = math.inf  # no (or pulling) contact: the CoP is undefined
    cop = max(0.0, cx - (hl - tol.cop_margin), cy - (hw - tol.cop_margin))
    out = {"normal_force": normal, "friction": max(0.0, fric), "cop": cop}
    details = {"min_normal_force": float(fz.min()), "max_cop_x": float(cx), "max_cop_y": float(cy),
               "max_yaw_torque": float(np.abs(F[:, 5]).max()),
               "max_friction_ratio": float(np.nanmax(np.hypot(F[:, 0], F[:, 1]) / safe))}
    if tol.yaw_torque_mu is not None:
        out["yaw_torque"] = max(0.0, float(np.max(np.abs(F[:, 5]) - tol.yaw_torque_mu * fz)))
    return out, details


def plastic_impact(wm: WalkingModel, q: np.ndarray, v_minus: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Post-impact velocity and impulse (right sole frame) of a plastic 6D impact of the right sole:
    ``M (v+ - v-) = J_R^T Lambda``, ``J_R v+ = 0`` (the left foot is free after the impact)."""
    model, data = wm.model, wm.data
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    J = pin.computeFrameJacobian(model, data, q, wm.right, pin.LOCAL)
    nv = model.nv
    K = np.block([[M, -J.T], [J, np.zeros((6, 6))]])
    sol = np.linalg.solve(K, np.concatenate([M @ v_minus, np.zeros(6)]))
    return sol[:nv], sol[nv:]


def impact_loss(wm: WalkingModel, q: np.ndarray, v_minus: np.ndarray) -> float:
    """Kinetic energy lost in the plastic impact, 1/2 (v+ - v-)^T M (v+ - v-) [J]."""
    v_plus, _ = plastic_impact(wm, q, v_minus)
    M = pin.crba(wm.model, wm.data, q)
    M = np.triu(M) + np.triu(M, 1).T
    dv = v_plus - v_minus
    return float(0.5 * dv @ M @ dv)


def impact_checks(wm: WalkingModel, sd: StanceDynamics, tol: WalkingTolerances, hl: float, hw: float) -> dict:
    """Impact + mirror periodicity of the velocities, impulse (cone, CoP, yaw), trailing-foot lift-off."""
    mu = tol.friction_mu
    v_plus, lam = plastic_impact(wm, sd.q[-1], sd.v[-1])
    vj0 = sd.v[0, wm.idx_v]
    per = float(np.max(np.abs(mirror_joints(v_plus[wm.idx_v]) - vj0)))
    cone = max(0.0, tol.min_impulse - lam[2], float(np.hypot(lam[0], lam[1]) - mu * lam[2]))
    lz = max(lam[2], 1e-12)
    icop = max(0.0, abs(lam[4]) / lz - (hl - tol.cop_margin), abs(lam[3]) / lz - (hw - tol.cop_margin))
    # right sole corner velocities at t = 0 (the trailing foot lifts off, no corner moves down)
    model, data = wm.model, wm.data
    pin.forwardKinematics(model, data, sd.q[0], sd.v[0])
    pin.updateFramePlacements(model, data)
    vr = pin.getFrameVelocity(model, data, wm.right, pin.LOCAL)
    R = data.oMf[wm.right].rotation
    corners = np.array([[sx * hl, sy * hw, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
    vz = np.array([(R @ (vr.linear + np.cross(vr.angular, c)))[2] for c in corners])
    viol = {"impact_periodicity": per, "impact_impulse": float(cone), "impulse_cop": float(icop),
            "trailing_foot_lift": max(0.0, float(-vz.min()))}
    if tol.yaw_torque_mu is not None:
        viol["impulse_yaw"] = max(0.0, float(abs(lam[5]) - tol.yaw_torque_mu * lam[2]))
    dv = v_plus - sd.v[-1]
    M = pin.crba(model, data, sd.q[-1])
    M = np.triu(M) + np.triu(M, 1).T
    return {"violations": viol,
            "details": {"impact_impulse_z": float(lam[2]), "impact_loss": float(0.5 * dv @ M @ dv)}}


def _rot_angle(R: np.ndarray) -> float:
    return float(np.linalg.norm(pin.log3(R)))


def _task_value(tau: Mapping, name: str):
    return float(tau[name]) if name in tau else None


def ground_frame(tau: Mapping) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(gravity, up, forward) in the stance sole frame for the task's ground slope."""
    a = float(tau.get("ground_slope", 0.0))
    g = GRAVITY * np.array([-math.sin(a), 0.0, -math.cos(a)])
    return g, np.array([math.sin(a), 0.0, math.cos(a)]), np.array([math.cos(a), 0.0, -math.sin(a)])


def _mean(t, y):
    return float(np.trapezoid(y, t) / (t[-1] - t[0])) if hasattr(np, "trapezoid") else float(np.trapz(y, t) / (t[-1] - t[0]))


def validate_walking_trajectory(model_cache: ModelCache | None, tau: Mapping[str, float], X, T,
                                U=None, extras: Mapping | None = None,
                                tol: WalkingTolerances | Mapping | None = None) -> ValidationReport:
    """Re-check one walking step with Pinocchio.

    Works for a stored solution (X, T, U, extras) and for a network prediction (X and T only): the
    checks that need U / base_q / base_v / stance_wrench are only run when those are given.
    ``tau`` maps the task space's parameter names to values (either task set of problem.py); a name
    absent from ``tau`` skips its check or takes the nominal value.
    """
    tol = WalkingTolerances.from_dict(tol)
    cache = model_cache if model_cache is not None else ModelCache()
    wm = cache.get(**morphology(tau))
    gvec, up, fwd = ground_frame(tau)
    wm.model.gravity = pin.Motion(gvec, np.zeros(3))  # per task (the cached model is shared)
    X = np.asarray(X, dtype=float)
    T = float(np.asarray(T).reshape(()))
    extras = dict(extras or {})
    hl = tol.sole_half_length if tol.sole_half_length is not None else SOLE_HALF_LENGTH
    hw = tol.sole_half_width if tol.sole_half_width is not None else SOLE_HALF_WIDTH
    viol: dict[str, float] = {}
    details: dict[str, float] = {"T": T}

    if not np.all(np.isfinite(X)) or not math.isfinite(T) or T <= 0:
        viol["finite"] = math.inf
        return ValidationReport.from_checks(viol, {"finite": 0.0}, details)

    sd = stance_dynamics(wm, X, T)
    L = X.shape[0]
    h = T / (L - 1)
    qj, vj = X[:, :N_JOINTS], X[:, N_JOINTS:]

    # kinematic consistency of the samples (trapezoidal defect)
    viol["velocity_consistency"] = float(np.max(np.abs((qj[1:] - qj[:-1]) / h - 0.5 * (vj[1:] + vj[:-1]))))

    # inverse dynamics residual (stored solutions)
    wrench_sets = [sd.wrench]
    if U is not None and extras.get("stance_wrench") is not None:
        U = np.asarray(U, dtype=float)
        Fs = np.asarray(extras["stance_wrench"], dtype=float)
        res = np.empty_like(sd.rnea)
        for k in range(L):
            gen = np.zeros(wm.model.nv)
            gen[wm.idx_v] = U[k]
            res[k] = sd.rnea[k] - gen - sd.jac[k].T @ Fs[k]
        rot = np.array([np.abs(res[:, :3]).max(), np.abs(res[:, 3:6]).max(), np.abs(res[:, 6:]).max()])
        viol["inverse_dynamics_joints"] = float(rot[2])
        viol["inverse_dynamics_base_force"] = float(rot[0])
        viol["inverse_dynamics_base_moment"] = float(rot[1])
        details["torque_mismatch"] = float(np.max(np.abs(sd.tau - U)))
        details["wrench_mismatch"] = float(np.max(np.abs(sd.wrench - Fs)))
        wrench_sets.append(Fs)
    elif extras.get("stance_wrench") is not None:
        wrench_sets.append(np.asarray(extras["stance_wrench"], dtype=float))

    # stance foot: fixed flat at the origin (stored base pose / velocity)
    if extras.get("base_q") is not None:
        bq = np.asarray(extras["base_q"], dtype=float)
        Qs = np.array([wm.full_q(bq[k], qj[k]) for k in range(L)])
        Ms = frame_placements(wm, Qs, wm.left)
        viol["stance_foot_drift"] = max(float(np.linalg.norm(M.translation)) for M in Ms)
        viol["stance_foot_rotation"] = max(_rot_angle(M.rotation) for M in Ms)
        if extras.get("base_v") is not None:
            bv = np.asarray(extras["base_v"], dtype=float)
            sv = []
            for k in range(L):
                J = pin.computeFrameJacobian(wm.model, wm.data, Qs[k], wm.left, pin.LOCAL)
                sv.append(np.max(np.abs(J @ wm.full_v(bv[k], vj[k]))))
            viol["stance_foot_velocity"] = float(max(sv))

    # contact wrench: unilateral, friction cone, CoP in the sole, yaw torque (implied and, if given, stored)
    per = [wrench_checks(F, tol, hl, hw) for F in wrench_sets]
    for name in per[0][0]:
        viol[name] = max(p[0][name] for p in per)
    details.update(per[0][1])

    # joint limits, stance knee bound
    ls = tol.limit_scale
    viol["joint_position_limit"] = float(max(0.0, np.max(wm.q_lower - qj), np.max(qj - wm.q_upper)))
    viol["joint_velocity_limit"] = float(max(0.0, np.max(np.abs(vj) - ls * wm.v_limit)))
    torques = [sd.tau] + ([np.asarray(U, dtype=float)] if U is not None else [])
    viol["torque_limit"] = float(max(0.0, max(np.max(np.abs(tq) - ls * wm.tau_limit) for tq in torques)))
    details["max_implied_torque"] = float(np.max(np.abs(sd.tau)))
    if tol.knee_min is not None:
        viol["stance_knee"] = max(0.0, float(tol.knee_min - qj[:, 3].min()))
    details["min_stance_knee"] = float(qj[:, 3].min())

    # pelvis: tilt from the vertical, heading
    Pb = np.array([pin.XYZQUATToSE3(q[:7]).translation for q in sd.q])
    Rb = np.array([pin.XYZQUATToSE3(q[:7]).rotation for q in sd.q])
    tilt = np.arccos(np.clip(Rb[:, :, 2] @ up, -1.0, 1.0))
    yaw = np.arcsin(np.clip(Rb[:, 1, 0], -1.0, 1.0))
    if tol.max_pelvis_tilt is not None:
        viol["pelvis_tilt"] = max(0.0, float(tilt.max() - tol.max_pelvis_tilt))
    if tol.max_pelvis_yaw is not None:
        viol["pelvis_yaw"] = max(0.0, float(np.abs(yaw).max() - tol.max_pelvis_yaw))
    details["max_pelvis_tilt"] = float(tilt.max())
    details["max_pelvis_yaw"] = float(np.abs(yaw).max())
    roll = np.arcsin(np.clip(np.abs(Rb[:, 1, 2]), 0.0, 1.0))
    if tol.max_pelvis_roll is not None:
        viol["pelvis_roll"] = max(0.0, float(roll.max() - tol.max_pelvis_roll))
    details["max_pelvis_roll"] = float(roll.max())

    # swing foot (on the FK-derived base: the stance foot is at the origin)
    Mr = frame_placements(wm, sd.q, wm.right)
    step_length = _task_value(tau, "step_length")
    step_width = _task_value(tau, "step_width")
    sh = float(tau.get("step_height", 0.0))
    if step_length is not None and step_width is not None:
        target_end = np.array([step_length, -step_width, sh])
        target_start = np.array([-step_length, -step_width, -sh])
        viol["landing_position"] = float(np.linalg.norm(Mr[-1].translation - target_end))
        viol["initial_foot_position"] = float(np.linalg.norm(Mr[0].translation - target_start))
    viol["landing_orientation"] = _rot_angle(Mr[-1].rotation)
    viol["initial_foot_orientation"] = _rot_angle(Mr[0].rotation)
    P = np.array([M.translation for M in Mr])
    s = sd.t / T
    clearance = _task_value(tau, "clearance")
    line, req = swing_profile(s, clearance if clearance is not None else 0.0, sh,
                              float(tau.get("apex_timing", 0.5)), tol.apex_warp)
    details["swing_height_mid"] = float(np.interp(0.5 * T, sd.t, P[:, 2]))
    details["swing_height_max"] = float(P[:, 2].max())
    if clearance is not None:  # the clearance profile over the whole swing (all samples)
        viol["clearance"] = max(0.0, float(np.max(req[1:-1] - P[1:-1, 2])))
    lowest = np.array([sole_corners(M, hl, hw)[:, 2].min() for M in Mr])
    viol["swing_foot_penetration"] = max(0.0, float(np.max(line - lowest)))
    if tol.min_foot_separation is not None:
        viol["foot_separation"] = max(0.0, float(np.max(P[1:-1, 1] + tol.min_foot_separation)))
    details["max_swing_y"] = float(P[1:-1, 1].max())
    # landing speed: the swing sole's velocity just before impact (LOCAL = ground axes when flat)
    pin.forwardKinematics(wm.model, wm.data, sd.q[-1], sd.v[-1])
    vland = pin.getFrameVelocity(wm.model, wm.data, wm.right, pin.LOCAL_WORLD_ALIGNED)
    if tol.max_landing_speed is not None:
        viol["landing_speed"] = max(0.0, float(np.abs(vland.linear).max() - tol.max_landing_speed))
    if tol.max_landing_angular_speed is not None:
        viol["landing_angular_speed"] = max(0.0, float(np.abs(vland.angular).max() - tol.max_landing_angular_speed))
    details["landing_speed"] = float(np.linalg.norm(vland.linear))
    details["landing_angular_speed"] = float(np.linalg.norm(vland.angular))

    # gait features of the 16-parameter task
    if "touchdown_speed" in tau:
        # an upper bound on the landing sole's downward normal speed (problem option touchdown: 'bound';
        # an 'equality' solution meets it too)
        viol["touchdown_speed"] = max(0.0, -(float(vland.linear[2]) + float(tau["touchdown_speed"])))
    if "pelvic_rotation" in tau:
        viol["pelvic_rotation"] = abs(float(Rb[-1, 1, 0]) - math.sin(float(tau["pelvic_rotation"])))
    if "pelvis_height" in tau:
        thigh = float(tau.get("thigh_length", THIGH_LENGTH * float(tau.get("thigh_scale", 1.0))))
        shank = float(tau.get("shank_length", SHANK_LENGTH * float(tau.get("shank_scale", 1.0))))
        straight = -HIP_OFFSET[2] + thigh + shank + ANKLE_HEIGHT
        viol["pelvis_height"] = abs(_mean(sd.t, Pb @ up) - float(tau["pelvis_height"]) * straight)
    if "trunk_pitch" in tau:
        viol["trunk_pitch"] = abs(_mean(sd.t, Rb[:, :, 2] @ fwd) - math.sin(float(tau["trunk_pitch"])))
    if "pelvis_sway" in tau and step_width is not None:
        viol["pelvis_sway"] = abs(_mean(sd.t, Pb[:, 1]) + float(tau["pelvis_sway"]) * step_width)

    # periodicity of the joint positions through the mirror map (positions are continuous at impact)
    if tol.periodicity is not None:
        viol["periodicity"] = float(np.max(np.abs(mirror_joints(qj[-1]) - qj[0])))
        imp = impact_checks(wm, sd, tol, hl, hw)
        viol.update(imp["violations"])
        details.update(imp["details"])

    # duration
    if "duration" in tau:
        viol["duration"] = abs(T - float(tau["duration"]))
    else:
        T_min, T_max = _task_value(tau, "T_min"), _task_value(tau, "T_max")
        if T_min is not None or T_max is not None:
            lo = T_min if T_min is not None else -math.inf
            hi = T_max if T_max is not None else math.inf
            viol["duration"] = max(0.0, lo - T, T - hi)

    limits = {k: getattr(tol, k) for k in viol}
    return ValidationReport.from_checks(viol, limits, details)


# problem option -> tolerance field (the NLP's modelling bounds, checked as the NLP has them)
CONFIG_TOLERANCES = {"friction_mu": "friction_mu", "yaw_torque_mu": "yaw_torque_mu", "knee_min": "knee_min",
                     "max_pelvis_tilt": "max_pelvis_tilt", "max_pelvis_yaw": "max_pelvis_yaw", "max_pelvis_roll": "max_pelvis_roll",
                     "foot_separation": "min_foot_separation", "max_landing_speed": "max_landing_speed",
                     "max_landing_angular_speed": "max_landing_angular_speed", "min_impulse": "min_impulse"}


class WalkingValidator(Validator):
    """The walking step's validator for the pipeline, with one model cache per process.

    The NLP's modelling bounds (yaw torque, knee, pelvis, foot separation, landing speed, friction
    coefficient) are taken from the problem config, resolved with its variant's preset; its
    robustness margins (min_normal_force 50 N, cop_margin 2 cm) are not: validation checks the
    physical limits (WalkingTolerances).
    """

    tolerances_cls = WalkingTolerances
    config_tolerances = CONFIG_TOLERANCES
    # Dynamically feasible (issue 9's first level): the implied stance wrench inside the friction cone
    # with the CoP in the sole, torques and velocities within limits, the swing foot above the ground,
    # and the landing within 2 cm / 0.05 rad of the target; not the mm-level consistency checks.
    levels = {"dynamic": (("normal_force", "friction", "cop", "torque_limit", "joint_velocity_limit",
                           "joint_position_limit", "swing_foot_penetration", "landing_position",
                           "landing_orientation"), {"landing_position": 0.02, "landing_orientation": 0.05})}

    def __init__(self, model_cache: ModelCache | None = None):
        self._cache = model_cache

    def tolerances(self, problem_config: Mapping | None = None, overrides=None) -> WalkingTolerances:
        if problem_config and not isinstance(overrides, WalkingTolerances):
            from .problem import resolve_options

            try:
                opts = resolve_options({k: v for k, v in dict(problem_config).items()})
            except Exception:  # a foreign or partial section: take what it names
                opts = dict(problem_config)
            from_cfg = {tol: (None if opts.get(key) is None else float(opts[key]))
                        for key, tol in CONFIG_TOLERANCES.items() if key in opts}
            if from_cfg.get("friction_mu") is None:
                from_cfg.pop("friction_mu", None)
            if from_cfg.get("min_impulse") is None:
                from_cfg.pop("min_impulse", None)
            if opts.get("apex_warp") is not None:
                from_cfg["apex_warp"] = str(opts["apex_warp"])
            return WalkingTolerances.from_dict({**from_cfg, **dict(overrides or {})})
        return super().tolerances(problem_config, overrides)

    @property
    def model_cache(self) -> ModelCache:
        if self._cache is None:
            self._cache = ModelCache()
        return self._cache

    def check(self, tau, X, T, U=None, extras=None, *, tol, problem_config=None) -> ValidationReport:
        return validate_walking_trajectory(self.model_cache, tau, X, T, U, extras, tol=tol)


VALIDATOR = WalkingValidator()
