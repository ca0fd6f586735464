"""Left/right mirror map of Talos' legs (reflection through the sagittal x-z plane of the base).

Joint order is LEG_JOINT_NAMES (left 1..6, right 1..6). Joints 1 (hip yaw, z axis), 2 (hip roll,
x axis) and 6 (ankle roll, x axis) change sign; joints 3, 4, 5 (pitch, y axis) keep it; the legs
swap.  The map is an involution and, the URDF kinematics being exactly symmetric, maps the left
sole's pose (in the base frame) onto the mirror of the right sole's pose.

Base coordinates (Pinocchio free flyer: q = [x, y, z, qx, qy, qz, qw], v = [v_lin, omega] in the
base frame): y -> -y, quaternion (qx, qy, qz, qw) -> (-qx, qy, -qz, qw) (R -> S R S with
S = diag(1, -1, 1)), v_lin (vx, vy, vz) -> (vx, -vy, vz), omega (wx, wy, wz) -> (-wx, wy, -wz).
Wrenches expressed in a frame (force, torque) transform like (vx, -vy, vz, -tx, ty, -tz).
"""
from __future__ import annotations

import numpy as np

# Per-joint sign within one leg (joints 1..6): yaw, roll, pitch, pitch, pitch, roll.
LEG_SIGNS = np.array([-1.0, -1.0, 1.0, 1.0, 1.0, -1.0])
JOINT_SIGNS = np.concatenate([LEG_SIGNS, LEG_SIGNS])
JOINT_PERM = np.concatenate([np.arange(6, 12), np.arange(0, 6)])  # mirrored[i] = s_i * x[perm[i]]

BASE_Q_SIGNS = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0])
BASE_V_SIGNS = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
WRENCH_SIGNS = BASE_V_SIGNS  # (f, tau): same as a twist (v, omega) under the reflection


def mirror_q(q12):
    """Mirror 12 joint positions (numpy, any leading dims: last axis is the joint)."""
    q12 = np.asarray(q12)
    return q12[..., JOINT_PERM] * JOINT_SIGNS


def mirror_joints(q12, v12=None):
    """Mirror map of joint positions (and velocities). Returns q' or (q', v')."""
    qm = mirror_q(q12)
    if v12 is None:
        return qm
    return qm, mirror_q(v12)


def mirror_joints_casadi(x12):
    """CasADi version (SX/MX/DM column of 12 entries): returns the mirrored column."""
    import casadi as ca

    return ca.vertcat(*[float(JOINT_SIGNS[i]) * x12[int(JOINT_PERM[i])] for i in range(12)])


def mirror_base(qb7=None, vb6=None):
    """Mirror of the free-flyer coordinates (numpy). Returns q', v' (None where not given)."""
    qm = None if qb7 is None else np.asarray(qb7) * BASE_Q_SIGNS
    vm = None if vb6 is None else np.asarray(vb6) * BASE_V_SIGNS
    return qm, vm


def mirror_full(q19, v18=None):
    """Mirror of a full free-flyer state of the reduced model (numpy)."""
    q19 = np.asarray(q19, dtype=float)
    qm = np.concatenate([q19[:7] * BASE_Q_SIGNS, mirror_q(q19[7:])])
    if v18 is None:
        return qm
    v18 = np.asarray(v18, dtype=float)
    vm = np.concatenate([v18[:6] * BASE_V_SIGNS, mirror_q(v18[6:])])
    return qm, vm
