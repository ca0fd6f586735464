"""Synthetic, physically consistent reference trajectories (a test fixture: validator and figure checks).

These are not optimal: they are built by inverse kinematics so that every validation check has a
known-good input, independently of the trajectory-optimisation code.

``walking_reference`` : the right foot follows a minimum-jerk path from (-L, -w, 0) to (+L, -w, 0)
with the height profile ``h (4 s (1 - s))^2`` while the left sole stays at the origin, the base
stays level at a fixed height and the centre of mass stays above the left sole. The IK is solved on
a fine grid (``oversample`` x finer than the output), velocities and accelerations are finite
differences on that grid (errors ~1e-6), and the torques and stance wrench come from ``pin.rnea``
with those accurate accelerations and the 18x18 contact split.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from gtl_pipeline.robots import half_sitting
from gtl_pipeline.problems.talos_walk.ik import stance_ik
from gtl_pipeline.robots.legs_model import N_JOINTS, WalkingModel
from gtl_pipeline.robots.talos import ANKLE_HEIGHT, HIP_OFFSET, SHANK_LENGTH, THIGH_LENGTH


@dataclass
class WalkingReference:
    t: np.ndarray        # [L_T]
    X: np.ndarray        # [L_T, 24]
    T: float
    U: np.ndarray        # [L_T, 12]
    extras: dict         # base_q [L_T,7], base_v [L_T,6], stance_wrench [L_T,6]
    tau: dict            # the 8 task names of the 'smooth' variant (robot morphology)
    gait: dict           # the step's own values of the gait features of the 16-parameter task


def _min_jerk(s):
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def contact_split(wm: WalkingModel, q: np.ndarray, v: np.ndarray, a: np.ndarray):
    """(tau [12], wrench [6]) with rnea(q, v, a) = S^T tau + J_left^T wrench."""
    model, data = wm.model, wm.data
    rhs = pin.rnea(model, data, q, v, a).copy()
    J = pin.computeFrameJacobian(model, data, q, wm.left, pin.LOCAL)
    ST = np.zeros((model.nv, N_JOINTS))
    ST[wm.idx_v, np.arange(N_JOINTS)] = 1.0
    sol = np.linalg.solve(np.hstack([ST, J.T]), rhs)
    return sol[:N_JOINTS], sol[N_JOINTS:]


def walking_reference(wm: WalkingModel, L_T: int = 41, T: float = 0.8, step_length: float = 0.1,
                      step_width: float = 0.17, clearance: float = 0.05, base_height: float = 1.0,
                      oversample: int = 20, T_min: float = 0.6, T_max: float = 1.2) -> WalkingReference:
    model = wm.model
    n_f = oversample * (L_T - 1) + 1
    tf = np.linspace(0.0, T, n_f)
    s = tf / T
    x = -step_length + 2 * step_length * _min_jerk(s)
    z = clearance * (4 * s * (1 - s)) ** 2
    q = wm.full_q(np.array([0.0, 0.0, base_height, 0, 0, 0, 1]), half_sitting())
    Qf = np.zeros((n_f, model.nq))
    for k in range(n_f):
        target = pin.SE3(np.eye(3), np.array([x[k], -step_width, z[k]]))
        q = stance_ik(wm, q, target, base_height, np.zeros(2))
        Qf[k] = q
    hf = tf[1] - tf[0]
    # velocities / accelerations in the tangent space (difference the configurations on the group)
    D = np.array([pin.difference(model, Qf[k], Qf[k + 1]) for k in range(n_f - 1)]) / hf
    Vf = np.zeros((n_f, model.nv))
    Vf[1:-1] = 0.5 * (D[1:] + D[:-1])
    Vf[0] = 1.5 * D[0] - 0.5 * D[1]
    Vf[-1] = 1.5 * D[-1] - 0.5 * D[-2]
    Af = np.gradient(Vf, hf, axis=0, edge_order=2)
    idx = np.arange(0, n_f, oversample)
    Q, V, A = Qf[idx], Vf[idx], Af[idx]
    U = np.zeros((L_T, N_JOINTS))
    W = np.zeros((L_T, 6))
    for k in range(L_T):
        U[k], W[k] = contact_split(wm, Q[k], V[k], A[k])
    X = np.hstack([Q[:, wm.idx_q], V[:, wm.idx_v]])
    tau = {"step_length": step_length, "step_width": step_width, "clearance": clearance,
           "T_min": T_min, "T_max": T_max, "thigh_scale": 1.0, "shank_scale": 1.0, "payload_mass": 0.0}
    # the synthetic step's gait features (16-parameter task names, robot morphology kept)
    t = tf[idx]
    mean = lambda y: float(np.trapezoid(y, t) / T) if hasattr(np, "trapezoid") else float(np.trapz(y, t) / T)  # noqa: E731
    straight = -HIP_OFFSET[2] + THIGH_LENGTH + SHANK_LENGTH + ANKLE_HEIGHT
    gait = {"duration": T, "step_height": 0.0, "apex_timing": 0.5, "ground_slope": 0.0,
            "pelvis_height": mean(Q[:, 2]) / straight, "trunk_pitch": 0.0,
            "pelvis_sway": -mean(Q[:, 1]) / step_width, "pelvic_rotation": 0.0, "touchdown_speed": 0.0}
    return WalkingReference(t=t, X=X, T=T, U=U,
                            extras={"base_q": Q[:, :7].copy(), "base_v": V[:, :6].copy(), "stance_wrench": W},
                            tau=tau, gait=gait)
