"""Balance feedback on top of the joint tracker: what keeps a tracked gait up when its plan alone would not.

Joint tracking makes the legs follow the plan; nothing in it reacts when the closed loop drifts
from the plan. With a stiff ankle servo a few mrad of ankle error are tens of N m of ankle torque,
i.e. centimetres of CoP: the CoP reaches the sole's edge, the foot rolls and the whole robot,
joints tracked, rotates about that edge (docs/simulation.md). This module adds the feedbacks of a
walking controller, acting only on simulated sensor readings (IMU, joint encoders and torques, sole
forces) and the plan's reference of the current instant, never the plan's future:

- **Ankle strategy** (on by default): foot damping control of the stance ankle on the measured
  joint torque (Kajita et al., IROS 2010): the pitch and roll targets move by
  ``d(dq)/dt = -(tau_meas - tau_target) / ankle_d - dq / ankle_t``, so that the ankle torque, hence
  the CoP, follows the target instead of the stiff servo's; the target is the plan's ankle torque
  with the CoP moved by ``cop_k * (xi - xi_plan)`` (the capture-point CoP law of Englsberger et
  al., IROS 2011; kept ``cop_edge`` inside the sole), xi = c + c_dot / omega0 the capture point of
  the CoM relative to the stance sole (leg odometry: IMU and encoders, exact while the sole does not
  slip), xi_plan the plan's at the same instant.
- **Pelvis attitude through the stance leg** (on by default; the hip strategy of SIMBICON, Yin,
  Loken and van de Panne 2007): the IMU's gravity direction in the pelvis frame against the plan's
  gives the tilt error e (roll, pitch), the gyro its rate; the stance leg's joints turn the stance
  sole, seen from the pelvis, by ``torso_kp * e + torso_kd * de/dt`` (the sole's position in the
  pelvis frame kept).
- Off by default (no gain on the tuning walks): swing-foot placement on the capture point
  (``step_k``, faded in over ``placement_start`` .. ``placement_full`` of the step, at most
  ``max_shift``), the swing sole levelled against the pelvis tilt (``level_k``), extra swing
  clearance (``clearance * sin(pi * phase)`` on the swing sole's height).

The leg corrections are joint displacements dq from the damped least-squares inverse of each leg's
sole Jacobian in the pelvis frame (6 x 6, at the plan's sample), each joint's share clipped at
``max_joint``; all are added to the servos' position targets, so the torque applied is still
Kp (q_ref + dq - q) + ..., clipped at the motors' torque limits. At a step switch the leg
corrections are carried into the next step's reference blend (walk.py, `carried`); the ankle
offsets stay in this object's state.

The defaults (`BalanceGains`) were chosen on walks of seeds 1 and 2, never on seed 0, the one the
results are measured on (docs/simulation.md).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin

from gtl_pipeline.robots import talos

GRAVITY = 9.81
NJ = 12


@dataclass(frozen=True)
class BalanceGains:
    torso_kp: float = 0.5  # rad of stance-leg correction per rad of pelvis tilt error
    torso_kd: float = 0.02  # s
    step_k: float = 0.0  # m of swing-sole shift per m of capture-point error (tried 0.2-1.0: no gain or worse)
    level_k: float = 0.0  # fraction of the pelvis tilt error the swing sole compensates
    placement_start: float = 0.2  # fraction of the step where the placement correction starts to fade in
    placement_full: float = 0.7  # ... and is complete
    max_shift: float = 0.06  # m, the largest swing-sole shift
    max_turn: float = 0.2  # rad, the largest correction of a sole's orientation
    damping: float = 0.03  # damped least squares: (J J^T + damping^2 I) (m, rad: near a straight knee)
    max_joint: float = 0.15  # rad, the largest correction of one joint (placement and attitude parts)
    ankle_d: float = 240.0  # N m s/rad: stance-ankle damping control on the measured torque (0: off)
    ankle_t: float = 0.5  # s: its offset returns to the plan's angle with this time constant
    ankle_max: float = 0.1  # rad, the largest ankle offset
    cop_k: float = 2.0  # CoP shift per m of capture-point error (the ankle strategy, through ankle_d)
    cop_edge: float = 0.01  # m, the commanded CoP stays this far inside the sole
    clearance: float = 0.0  # m, extra swing-sole height at mid-swing (clearance * sin(pi * phase))

    @classmethod
    def off(cls) -> "BalanceGains":
        return cls(torso_kp=0.0, torso_kd=0.0, step_k=0.0, level_k=0.0, ankle_d=0.0)

    def with_(self, **kw) -> "BalanceGains":
        return replace(self, **kw)


def _dls(J: np.ndarray, lam: float) -> np.ndarray:
    return J.T @ np.linalg.inv(J @ J.T + lam * lam * np.eye(J.shape[0]))


@dataclass
class StepReference:
    """What the feedback needs of one step's plan, at its samples: the planned pelvis gravity
    direction and angular velocity (pelvis frame), the planned capture point (stance-sole frame),
    and each leg's inverse sole Jacobian (pelvis frame)."""

    stance: int  # 0 left, 1 right
    g_ref: np.ndarray  # [L, 3]
    w_ref: np.ndarray  # [L, 3]
    xi_ref: np.ndarray  # [L, 2]
    inv_stance: np.ndarray  # [L, 6, 6]
    inv_swing: np.ndarray  # [L, 6, 6]


class BalanceFeedback:
    """dq [12] to add to the joint position targets, from the measured state (see the module docstring)."""

    def __init__(self, sim, gains: BalanceGains | None = None):
        self.sim = sim
        self.gains = gains or BalanceGains()
        pm = sim.pin_model
        self.model, self.data = pm, pm.createData()
        jids = [pm.getJointId(n) for n in talos.LEG_JOINT_NAMES]
        self.idx_q = np.array([pm.joints[j].idx_q for j in jids])
        self.idx_v = np.array([pm.joints[j].idx_v for j in jids])
        self.soles = (pm.getFrameId(talos.LEFT_SOLE_FRAME), pm.getFrameId(talos.RIGHT_SOLE_FRAME))
        self.mass = float(sum(pm.inertias[i].mass for i in range(pm.njoints)))
        m = sim.mj
        self._root = 1  # MuJoCo body of the pelvis (the free joint's body): its subtree is the robot
        self._ff_q = np.array([0, 0, 0, 0, 0, 0, 1.0])
        import mujoco

        self._mujoco = mujoco
        assert m.body_jntadr[self._root] >= 0
        self.dt = float(m.opt.timestep)
        self.ankle = np.zeros(NJ)  # the ankle damping controller's state (joint offsets)
        self._f6 = np.zeros(6)
        self._ankle_joints = {0: np.array([4, 5]), 1: np.array([10, 11])}  # ankle pitch, roll of each leg

    @property
    def active(self) -> bool:
        g = self.gains
        return any(x != 0 for x in (g.torso_kp, g.torso_kd, g.step_k, g.level_k, g.ankle_d, g.clearance))

    def prepare(self, q_ref: np.ndarray, v_ref: np.ndarray, stance: int) -> StepReference:
        """The plan's references at its L samples (q_ref, v_ref [L, 12], already mirrored for a right stance)."""
        pm, data = self.model, self.data
        L = len(q_ref)
        g_ref, w_ref, xi_ref = np.zeros((L, 3)), np.zeros((L, 3)), np.zeros((L, 2))
        inv_st, inv_sw = np.zeros((L, 6, 6)), np.zeros((L, 6, 6))
        st_f, sw_f = self.soles[stance], self.soles[1 - stance]
        cols = {0: self.idx_v[:6], 1: self.idx_v[6:]}
        lam = self.gains.damping
        for i in range(L):
            q = np.zeros(pm.nq)
            q[:7] = self._ff_q
            q[self.idx_q] = q_ref[i]
            pin.framesForwardKinematics(pm, data, q)
            # pelvis pose with the stance sole flat at the origin
            oMb = data.oMf[st_f].inverse()
            q[:7] = pin.SE3ToXYZQUAT(oMb)
            v = np.zeros(pm.nv)
            v[self.idx_v] = v_ref[i]
            pin.computeJointJacobians(pm, data, q)
            pin.framesForwardKinematics(pm, data, q)
            Jst = pin.getFrameJacobian(pm, data, st_f, pin.LOCAL)  # [6, nv]
            # the stance sole does not move: base twist from the joints' velocities
            vb = -np.linalg.solve(Jst[:, :6], Jst[:, 6:] @ v[6:])
            v[:6] = vb
            R = oMb.rotation
            g_ref[i] = R.T @ np.array([0.0, 0.0, 1.0])
            w_ref[i] = vb[3:]
            c = pin.centerOfMass(pm, data, q, v)
            vc = data.vcom[0]
            # stance sole at the origin, flat: its frame is the world's
            w0 = np.sqrt(GRAVITY / max(c[2], 0.3))
            xi_ref[i] = c[:2] + vc[:2] / w0
            # sole Jacobians in the pelvis frame (base at identity: world axes = pelvis axes)
            qb = q.copy()
            qb[:7] = self._ff_q
            pin.computeJointJacobians(pm, data, qb)
            pin.framesForwardKinematics(pm, data, qb)
            for f, out in ((st_f, inv_st), (sw_f, inv_sw)):
                J = pin.getFrameJacobian(pm, data, f, pin.LOCAL_WORLD_ALIGNED)
                leg = 0 if f == self.soles[0] else 1
                out[i] = _dls(J[:, cols[leg]], lam)
        return StepReference(stance=stance, g_ref=g_ref, w_ref=w_ref, xi_ref=xi_ref, inv_stance=inv_st, inv_swing=inv_sw)

    def _stance_force(self, d, stance: int) -> float:
        """Normal force on the stance sole [N] (the sole's force sensor), from MuJoCo's contacts."""
        mj = self._mujoco
        g = self.sim.sole_geoms[stance]
        f6 = self._f6
        total = 0.0
        for c in range(d.ncon):
            con = d.contact[c]
            if con.geom1 == g or con.geom2 == g:
                mj.mj_contactForce(self.sim.mj, d, c, f6)
                total += abs(f6[0])  # the contact frame's normal (the ground's z)
        return total

    def carried(self, dq: np.ndarray) -> np.ndarray:
        """The part of a correction that the next step's reference blend takes over (the ankle
        controller's offsets stay in its own state)."""
        return dq - self.ankle

    def measure(self, d, stance: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(gravity direction in the pelvis frame, pelvis angular velocity in the pelvis frame,
        capture point relative to the stance sole in its heading frame [2])."""
        mj = self._mujoco
        R = d.xmat[self._root].reshape(3, 3)
        g = R[2].copy()  # R^T e_z
        w = d.qvel[3:6].copy()  # free joint: angular velocity in the body frame
        mj.mj_subtreeVel(self.sim.mj, d)
        c = d.subtree_com[self._root] - d.site_xpos[self.sim.sole_sites[stance]]
        vc = d.subtree_linvel[self._root]
        Rs = d.site_xmat[self.sim.sole_sites[stance]].reshape(3, 3)
        yaw = np.arctan2(Rs[1, 0], Rs[0, 0])
        cy, sy = np.cos(yaw), np.sin(yaw)
        Rz = np.array([[cy, -sy], [sy, cy]])
        w0 = np.sqrt(GRAVITY / max(c[2], 0.3))
        xi = Rz.T @ (c[:2] + vc[:2] / w0)
        return g, w, xi

    def correction(self, d, ref: StepReference, i: int, phase: float, u_ref: np.ndarray | None = None) -> np.ndarray:
        """dq [12] at plan sample i, fraction `phase` of the step elapsed; u_ref [12] the plan's torques
        now (for the ankle damping control)."""
        gn = self.gains
        g, w, xi = self.measure(d, ref.stance)
        dxi = xi - ref.xi_ref[i]
        g_ref = ref.g_ref[i]
        e = np.cross(g, g_ref)  # pelvis tilt error (pelvis frame): R = R_ref exp(e)
        w_err = w - ref.w_ref[i]
        w_err = w_err - g_ref * float(g_ref @ w_err)  # roll / pitch rate only (no yaw)
        dq = np.zeros(NJ)
        st = slice(0, 6) if ref.stance == 0 else slice(6, 12)
        sw = slice(6, 12) if ref.stance == 0 else slice(0, 6)
        turn = _clip_norm(gn.torso_kp * e + gn.torso_kd * w_err, gn.max_turn)
        if np.any(turn):
            dq[st] = ref.inv_stance[i] @ np.concatenate([np.zeros(3), turn])
        fade = _smooth((phase - gn.placement_start) / max(gn.placement_full - gn.placement_start, 1e-9))
        shift = np.zeros(3)
        if gn.step_k and fade > 0:
            Rp = d.xmat[self._root].reshape(3, 3)
            Rs = d.site_xmat[self.sim.sole_sites[ref.stance]].reshape(3, 3)
            yaw = np.arctan2(Rs[1, 0], Rs[0, 0])
            dxy = _clip_norm(gn.step_k * dxi, gn.max_shift) * fade
            world = np.array([np.cos(yaw) * dxy[0] - np.sin(yaw) * dxy[1],
                              np.sin(yaw) * dxy[0] + np.cos(yaw) * dxy[1], 0.0])
            shift = Rp.T @ world
        level = _clip_norm(-gn.level_k * e, gn.max_turn)
        if gn.clearance and 0.0 < phase < 1.0:  # lift the swing sole a little more than planned (pelvis z)
            shift = shift + np.array([0.0, 0.0, gn.clearance * np.sin(np.pi * phase)])
        if np.any(shift) or np.any(level):
            dq[sw] = ref.inv_swing[i] @ np.concatenate([shift, level])
        np.clip(dq, -gn.max_joint, gn.max_joint, out=dq)
        if gn.ankle_d > 0 and u_ref is not None:
            # foot damping control: the stance ankle's reference yields to the difference between the
            # measured joint torque (the servo's output) and the plan's, so the ankle torque, hence the
            # CoP, follows the plan's; the offset returns to the plan's angle over ankle_t
            a = self.ankle
            j = self._ankle_joints[ref.stance]
            tau = d.actuator_force[self.sim.act[j]]
            target = u_ref[j].copy()
            if gn.cop_k:
                # ankle strategy on the capture point: the CoP moves by cop_k * dxi (sole frame), i.e. the
                # ankle torques by (pitch, roll) = fz * (dp_x, -dp_y), the CoP kept cop_edge inside the sole
                fz = self._stance_force(d, ref.stance)
                if fz > 50.0:
                    p_plan = np.array([target[0] / fz, -target[1] / fz])
                    lim = np.array([talos.SOLE_HALF_LENGTH, talos.SOLE_HALF_WIDTH]) - gn.cop_edge
                    p_cmd = np.clip(p_plan + gn.cop_k * dxi, -lim, lim)
                    target = np.array([fz * p_cmd[0], -fz * p_cmd[1]])
            a[j] += self.dt * (-(tau - target) / gn.ankle_d)
            a -= self.dt / gn.ankle_t * a
            np.clip(a, -gn.ankle_max, gn.ankle_max, out=a)
            dq = dq + a
        return dq


def sole_jacobian_inverse(pm: pin.Model, data, q12: np.ndarray, foot: int, damping: float = 0.03) -> np.ndarray:
    """Damped least-squares inverse [6, 6] of a leg's sole Jacobian in the pelvis frame (base at the
    identity: world axes are the pelvis axes), w.r.t. that leg's 6 joints; foot 0 left, 1 right."""
    jids = [pm.getJointId(n) for n in talos.LEG_JOINT_NAMES]
    q = np.zeros(pm.nq)
    q[6] = 1.0
    q[[pm.joints[j].idx_q for j in jids]] = q12
    idx_v = np.array([pm.joints[j].idx_v for j in jids])
    f = pm.getFrameId((talos.LEFT_SOLE_FRAME, talos.RIGHT_SOLE_FRAME)[foot])
    pin.computeJointJacobians(pm, data, q)
    pin.framesForwardKinematics(pm, data, q)
    J = pin.getFrameJacobian(pm, data, f, pin.LOCAL_WORLD_ALIGNED)
    return _dls(J[:, idx_v[6 * foot: 6 * foot + 6]], damping)


def swing_descent(sim, q12: np.ndarray, stance: int) -> np.ndarray:
    """Joint motion [12] per metre of vertical descent of the swing sole (pelvis z), the sole's
    orientation kept: what extends a late swing towards the ground."""
    pm = sim.pin_model
    inv = sole_jacobian_inverse(pm, pm.createData(), q12, 1 - stance)
    out = np.zeros(NJ)
    sw = slice(6, 12) if stance == 0 else slice(0, 6)
    out[sw] = inv @ np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.0])
    return out


def _smooth(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v if n <= limit or n == 0 else v * (limit / n)
