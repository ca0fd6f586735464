"""CasADi (SX) translation of the Pinocchio model tree of Talos' legs.

An immutable :class:`SymbolicModel` is built once from the numeric (default-morphology) Pinocchio
model: joint placements, revolute axes, spatial inertias, frames.  Its methods evaluate symbolic
(or numeric) expressions: forward kinematics, frame placements/velocities/accelerations, frame
Jacobians, centre of mass and RNEA with external 6D wrenches on frames.  The morphology enters
symbolically (see robots/talos.py for its meaning), so an NLP built once can be re-solved for any
morphology: ``morph = (thigh_scale, shank_scale, payload_kg)`` keeps the robot's aggregated upper
body; the 9-vector ``(thigh_scale, shank_scale, payload_kg, m, c_x, c_z, I_xx, I_yy, I_zz)``
replaces it by the (symmetrised) pelvis link plus a body of mass m, COM (c_x, 0, c_z) and principal
inertia diag(I) (`talos.load_talos_legs(..., upper_body=...)`); the 11-vector ``(..., H, W)`` is the
coupled patient-exoskeleton model: the same plus the thigh and shank links stretched with their
scales and the patient's legs of height H and weight W on the leg links
(`talos.load_talos_legs(..., patient_legs=(H, W))`).  ``gravity`` may be a 3-vector
(the gravity acceleration in the world frame, e.g. on a slope) instead of True / False.

Conventions are Pinocchio's: q = [base xyz, quaternion xyzw, 12 joints], v/a = [base linear, base
angular (base frame), 12 joints], motions and forces stacked (linear, angular), gravity -9.81 z.
External wrenches are given per frame name, expressed in that frame (LOCAL), as 6-vectors
(force, torque).  Functions accept either q (19) or ``base=(R, p)`` with the 12 joint angles.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import pinocchio as pin

from . import talos

_AXES = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2}


def cross(a, b):
    return ca.vertcat(a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def mv(R, x):
    return ca.vertcat(*[R[i, 0] * x[0] + R[i, 1] * x[1] + R[i, 2] * x[2] for i in range(3)])


def mtv(R, x):
    return ca.vertcat(*[R[0, i] * x[0] + R[1, i] * x[1] + R[2, i] * x[2] for i in range(3)])


def mm(A, B):
    return ca.mtimes(A, B)


def _rot_axis(axis: int, q):
    c, s = ca.cos(q), ca.sin(q)
    if axis == 0:
        return ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c, -s), ca.horzcat(0, s, c))
    if axis == 1:
        return ca.vertcat(ca.horzcat(c, 0, s), ca.horzcat(0, 1, 0), ca.horzcat(-s, 0, c))
    return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))


def quat_to_rot(quat):
    """Rotation matrix of a unit quaternion (x, y, z, w)."""
    x, y, z, w = quat[0], quat[1], quat[2], quat[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
        ca.horzcat(2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
        ca.horzcat(2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)),
    )


def rot_to_quat(R):
    """Symbolic (x, y, z, w) of a rotation matrix near identity (trace > -1): Shepperd's w-branch."""
    w = 0.5 * ca.sqrt(1 + R[0, 0] + R[1, 1] + R[2, 2])
    return ca.vertcat((R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w), w)


# SE3 = (R, p); Motion = (v, w); Force = (f, n)
def se3_act_motion(M, m):
    R, p = M
    w = mv(R, m[1])
    return (mv(R, m[0]) + cross(p, w), w)


def se3_actinv_motion(M, m):
    R, p = M
    return (mtv(R, m[0] - cross(p, m[1])), mtv(R, m[1]))


def se3_act_force(M, f):
    R, p = M
    ff = mv(R, f[0])
    return (ff, mv(R, f[1]) + cross(p, ff))


def se3_actinv_force(M, f):
    R, p = M
    return (mtv(R, f[0]), mtv(R, f[1] - cross(p, f[0])))


def se3_mul(A, B):
    return (mm(A[0], B[0]), A[1] + mv(A[0], B[1]))


def se3_inv(M):
    R, p = M
    return (R.T, -mtv(R, p))


def motion_cross_motion(a, b):
    return (cross(a[1], b[0]) + cross(a[0], b[1]), cross(a[1], b[1]))


def motion_cross_force(m, f):
    return (cross(m[1], f[0]), cross(m[1], f[1]) + cross(m[0], f[0]))


def inertia_apply(m, c, Ic, mot):
    """Spatial inertia (mass m, COM c, rotational inertia about the COM Ic) times a motion."""
    v, w = mot
    f = m * (v - cross(c, w))
    return (f, mv(Ic, w) + cross(c, f))


def _vec(x):
    return ca.vertcat(*[x[i] for i in range(x.shape[0])]) if not isinstance(x, (list, tuple)) else ca.vertcat(*x)


@dataclass(frozen=True)
class _Joint:
    parent: int
    kind: str  # 'ff' or 'r'
    axis: int
    R: np.ndarray
    p: np.ndarray
    p_scale: int  # 0: none, 1: thigh, 2: shank
    mass: float
    com: np.ndarray
    Ic: np.ndarray
    com_scale: int
    idx_v: int
    foot: bool = False


class SymbolicModel:
    """Immutable symbolic view of the reduced Talos legs model (default morphology as reference)."""

    def __init__(self, model: pin.Model | None = None):
        model = model if model is not None else talos.load_talos_legs()
        names = list(model.names)
        joints: list[_Joint | None] = [None]
        for i in range(1, model.njoints):
            jm = model.joints[i]
            short = jm.shortname()
            M = model.jointPlacements[i]
            I = model.inertias[i]
            joints.append(
                _Joint(
                    parent=int(model.parents[i]),
                    kind="ff" if short == "JointModelFreeFlyer" else "r",
                    axis=_AXES.get(short, -1),
                    R=M.rotation.copy(),
                    p=M.translation.copy(),
                    p_scale=1 if names[i] in talos.THIGH_SCALED_JOINTS else 2 if names[i] in talos.SHANK_SCALED_JOINTS else 0,
                    mass=float(I.mass),
                    com=I.lever.copy(),
                    Ic=I.inertia.copy(),
                    com_scale=1 if names[i] in talos.THIGH_BODIES else 2 if names[i] in talos.SHANK_BODIES else 0,
                    idx_v=int(jm.idx_v),
                    foot=names[i] in talos.FOOT_BODIES,
                )
            )
            if short not in _AXES and short != "JointModelFreeFlyer":
                raise ValueError(f"unsupported joint type {short}")
        self._joints = tuple(joints)
        self.names = tuple(names)
        self.njoints = model.njoints
        self.nq, self.nv = model.nq, model.nv
        self.frames = {
            f.name: (int(f.parentJoint), f.placement.rotation.copy(), f.placement.translation.copy())
            for f in model.frames
        }
        self.gravity = float(-model.gravity.linear[2])
        self.payload_offset = talos.PAYLOAD_OFFSET.copy()
        self.total_mass_default = float(sum(I.mass for I in model.inertias))
        P = talos.pelvis_inertia()
        self._pelvis = (float(P.mass), P.lever.copy(), P.inertia.copy())
        self.legs_mass = self.total_mass_default - float(model.inertias[1].mass)

    # ---------------------------------------------------------------- morphology
    @staticmethod
    def _morph(morph):
        if morph is None:
            return 1.0, 1.0, 0.0
        return morph[0], morph[1], morph[2]

    @staticmethod
    def _size(morph):
        if morph is None:
            return 3
        n = morph.numel() if hasattr(morph, "numel") else len(morph)
        if n not in (3, 9, 11):
            raise ValueError(f"morph must have 3, 9 or 11 entries, got {n}")
        return n

    @classmethod
    def _upper_body(cls, morph):
        """(m, c_x, c_z, Ixx, Iyy, Izz) of a 9- or 11-entry morphology, None for the robot's own upper body."""
        return None if cls._size(morph) == 3 else tuple(morph[i] for i in range(3, 9))

    @classmethod
    def _patient_legs(cls, morph):
        """The patient's leg segments (`talos.patient_leg_segments`) of an 11-entry morphology, else None."""
        if cls._size(morph) != 11:
            return None
        st, ss = morph[0], morph[1]
        return talos.patient_leg_segments(morph[9], morph[10], talos.THIGH_LENGTH * st, talos.SHANK_LENGTH * ss)

    def total_mass(self, morph=None):
        """Sum of the body masses of the morphology (symbolic where it is)."""
        legs = self._patient_legs(morph)
        tot = 0
        for i in range(1, self.njoints):
            for m, _, _ in self._inertias(i, morph, legs):
                tot = tot + m
        return tot

    def _placement(self, i, morph):
        J = self._joints[i]
        st, ss, _ = self._morph(morph)
        s = 1.0 if J.p_scale == 0 else (st if J.p_scale == 1 else ss)
        p = ca.vertcat(*[float(x) * s if float(x) != 0.0 else 0.0 for x in J.p])
        return (ca.DM(J.R) if not np.allclose(J.R, np.eye(3)) else ca.DM.eye(3), p)

    def _inertias(self, i, morph, legs=None):
        """[(mass, COM, rotational inertia about the COM)] of the bodies rigidly attached to joint i.
        ``legs``: `_patient_legs(morph)` (computed once per call of the caller)."""
        J = self._joints[i]
        st, ss, mp = self._morph(morph)
        s = 1.0 if J.com_scale == 0 else (st if J.com_scale == 1 else ss)
        if legs is None and self._size(morph) == 11:
            legs = self._patient_legs(morph)
        if J.kind != "ff" and legs is not None:  # the coupled model: stretched links + the patient's segments
            seg = "foot" if J.foot else {1: "thigh", 2: "shank"}.get(J.com_scale)
            if J.com_scale:
                m, c, Ic = talos.stretch_inertia(J.mass, J.com, J.Ic, s, xp=ca)
                terms = [(m, c, Ic)]
            else:
                terms = [(J.mass, ca.DM(J.com), ca.DM(J.Ic))]
            if seg is not None:
                pm, cx, cz, ixx, iyy, izz = legs[seg]
                terms.append((pm, ca.vertcat(cx, 0.0, cz), ca.diag(ca.vertcat(ixx, iyy, izz))))
            return terms
        c = ca.vertcat(float(J.com[0]), float(J.com[1]), float(J.com[2]) * s)
        if J.kind != "ff":
            return [(J.mass, c, ca.DM(J.Ic))]
        ub = self._upper_body(morph)
        if ub is None:
            terms = [(J.mass, c, ca.DM(J.Ic))]
        else:
            pm, pc, pI = self._pelvis
            m, cx, cz, ixx, iyy, izz = ub
            Iub = ca.diag(ca.vertcat(ixx, iyy, izz)) if isinstance(ixx, (ca.SX, ca.MX)) else ca.DM(np.diag([float(ixx), float(iyy), float(izz)]))
            terms = [(pm, ca.DM(pc), ca.DM(pI)), (m, ca.vertcat(cx, 0.0, cz), Iub)]
        terms.append((mp, ca.DM(self.payload_offset), ca.DM.zeros(3, 3)))
        return terms

    # ---------------------------------------------------------------- kinematics
    def _split(self, q, base):
        if base is None:
            q = _vec(q) if not isinstance(q, (ca.SX, ca.MX, ca.DM)) else q
            R = quat_to_rot(q[3:7])
            return (R, q[0:3]), q[7:]
        q = _vec(q) if not isinstance(q, (ca.SX, ca.MX, ca.DM)) else q
        return (base[0], base[1]), (q[7:] if q.shape[0] == self.nq else q)

    def joint_local(self, i, qj, base_M, morph):
        """liMi (parent to joint i) given the 12 joint angles ``qj`` and the base placement."""
        J = self._joints[i]
        if J.kind == "ff":
            return base_M
        P = self._placement(i, morph)
        Rq = _rot_axis(J.axis, qj[J.idx_v - 6])
        return (mm(P[0], Rq), P[1])

    def forward_kinematics(self, q, morph=None, base=None):
        """List of oMi (R, p) for joints 0..njoints-1 (index 0: universe = identity)."""
        base_M, qj = self._split(q, base)
        oM = [(ca.DM.eye(3), ca.DM.zeros(3))]
        for i in range(1, self.njoints):
            liMi = self.joint_local(i, qj, base_M, morph)
            J = self._joints[i]
            oM.append(liMi if J.parent == 0 else se3_mul(oM[J.parent], liMi))
        return oM

    def frame_of(self, name):
        j, R, p = self.frames[name]
        return j, (ca.DM(R), ca.DM(p))

    def frame_placement(self, q, frame, morph=None, base=None, oM=None):
        """oMf = (R, p) of a frame."""
        oM = oM if oM is not None else self.forward_kinematics(q, morph, base)
        j, jMf = self.frame_of(frame)
        return se3_mul(oM[j], jMf)

    def relative_placement(self, qj, frame, morph=None):
        """bMf: placement of a frame in the base frame, from the 12 joint angles only."""
        return self.frame_placement(qj, frame, morph, base=(ca.DM.eye(3), ca.DM.zeros(3)))

    def com(self, q, morph=None, base=None):
        oM = self.forward_kinematics(q, morph, base)
        tot, acc = 0, 0
        legs = self._patient_legs(morph)
        for i in range(1, self.njoints):
            for m, c, _ in self._inertias(i, morph, legs):
                acc = acc + m * (oM[i][1] + mv(oM[i][0], c))
                tot = tot + m
        return acc / tot

    def frame_jacobian(self, q, frame, morph=None, base=None, reference="LOCAL"):
        """6 x nv frame Jacobian (LOCAL or LOCAL_WORLD_ALIGNED), like pinocchio.computeFrameJacobian."""
        oM = self.forward_kinematics(q, morph, base)
        j, jMf = self.frame_of(frame)
        oMf = se3_mul(oM[j], jMf)
        support = []
        k = j
        while k > 0:
            support.append(k)
            k = self._joints[k].parent
        cols = [ca.SX.zeros(6, 1) for _ in range(self.nv)]
        for k in support:
            Jk = self._joints[k]
            if Jk.kind == "ff":
                units = [((ca.DM(np.eye(3)[:, d]), ca.DM.zeros(3)), d) for d in range(3)]
                units += [((ca.DM.zeros(3), ca.DM(np.eye(3)[:, d])), 3 + d) for d in range(3)]
            else:
                e = np.zeros(3)
                e[Jk.axis] = 1.0
                units = [((ca.DM.zeros(3), ca.DM(e)), Jk.idx_v)]
            for m, col in units:
                mw = se3_act_motion(oM[k], m)
                if reference == "LOCAL":
                    ml = se3_actinv_motion(oMf, mw)
                else:  # LOCAL_WORLD_ALIGNED
                    ml = (mw[0] - cross(oMf[1], mw[1]), mw[1])
                cols[col] = ca.vertcat(ml[0], ml[1])
        return ca.horzcat(*cols)

    # ---------------------------------------------------------------- dynamics
    def forward_pass(self, q, v, a, morph=None, base=None, gravity=True):
        """Pinocchio's RNEA forward pass: (oM, liM, v_i, a_i) with body (local) motions."""
        base_M, qj = self._split(q, base)
        v = _vec(v) if not isinstance(v, (ca.SX, ca.MX, ca.DM)) else v
        a = _vec(a) if not isinstance(a, (ca.SX, ca.MX, ca.DM)) else a
        zero = ca.DM.zeros(3)
        if isinstance(gravity, bool):
            g = ca.DM([0.0, 0.0, self.gravity if gravity else 0.0])
        else:  # a gravity acceleration vector (world frame): a_0 = -gravity
            g = -ca.vertcat(gravity[0], gravity[1], gravity[2])
        oM = [(ca.DM.eye(3), zero)]
        liM = [None]
        vel = [(zero, zero)]
        acc = [(g, zero)]  # a_0 = -gravity
        for i in range(1, self.njoints):
            J = self._joints[i]
            L = self.joint_local(i, qj, base_M, morph)
            liM.append(L)
            oM.append(L if J.parent == 0 else se3_mul(oM[J.parent], L))
            vp = se3_actinv_motion(L, vel[J.parent])
            ap = se3_actinv_motion(L, acc[J.parent])
            if J.kind == "ff":
                vi = (vp[0] + v[0:3], vp[1] + v[3:6])
                ai = (ap[0] + a[0:3], ap[1] + a[3:6])
            else:
                e = [0, 0, 0]
                qd, qdd = v[J.idx_v], a[J.idx_v]
                e[J.axis] = 1
                Sqd = (zero, ca.vertcat(*[qd if x else 0 for x in e]))
                vi = (vp[0], vp[1] + Sqd[1])
                cr = motion_cross_motion(vi, Sqd)
                ai = (ap[0] + cr[0], ap[1] + ca.vertcat(*[qdd if x else 0 for x in e]) + cr[1])
            vel.append(vi)
            acc.append(ai)
        return oM, liM, vel, acc

    def frame_motion(self, fp, frame):
        """(velocity, spatial acceleration) of a frame, LOCAL, from a forward pass ``fp``."""
        _, _, vel, acc = fp
        j, jMf = self.frame_of(frame)
        vf = se3_actinv_motion(jMf, vel[j])
        af = se3_actinv_motion(jMf, acc[j])
        return ca.vertcat(vf[0], vf[1]), ca.vertcat(af[0], af[1])

    def rnea(self, q, v, a, morph=None, fext=None, base=None, gravity=True, fp=None):
        """Generalised forces (nv) = M a + b - sum_f J_f^T fext_f  (fext in the LOCAL frame f)."""
        fp = fp if fp is not None else self.forward_pass(q, v, a, morph, base, gravity)
        oM, liM, vel, acc = fp
        f = [None] * self.njoints
        legs = self._patient_legs(morph)
        for i in range(1, self.njoints):
            fi = None
            for m, c, Ic in self._inertias(i, morph, legs):
                Ia = inertia_apply(m, c, Ic, acc[i])
                Iv = inertia_apply(m, c, Ic, vel[i])
                vx = motion_cross_force(vel[i], Iv)
                t = (Ia[0] + vx[0], Ia[1] + vx[1])
                fi = t if fi is None else (fi[0] + t[0], fi[1] + t[1])
            f[i] = fi
        for name, w in (fext or {}).items():
            j, jMf = self.frame_of(name)
            w = _vec(w) if not isinstance(w, (ca.SX, ca.MX, ca.DM)) else w
            fj = se3_act_force(jMf, (w[0:3], w[3:6]))
            f[j] = (f[j][0] - fj[0], f[j][1] - fj[1])
        tau = [None] * self.nv
        for i in range(self.njoints - 1, 0, -1):
            J = self._joints[i]
            if J.kind == "ff":
                for d in range(3):
                    tau[J.idx_v + d] = f[i][0][d]
                    tau[J.idx_v + 3 + d] = f[i][1][d]
            else:
                tau[J.idx_v] = f[i][1][J.axis]
            if J.parent > 0:
                fpar = se3_act_force(liM[i], f[i])
                f[J.parent] = (f[J.parent][0] + fpar[0], f[J.parent][1] + fpar[1])
        return ca.vertcat(*tau)
