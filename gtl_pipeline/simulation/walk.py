"""Chain planned steps into a walk in MuJoCo, tracked by the joint controller; log what the metrics read.

A planned step (`PlannedStep`) is the problem's left-stance step: joints X [L_T, 24] (positions,
velocities), duration T, joint torques U [L_T, 12], and where known the base pose and the stance
wrench in the stance-sole frame. Step k of a walk is executed as planned for even k (left stance)
and through the left/right mirror map (`robots.mirror`) for odd k (right stance): the periodic gait
of the problem, whose post-impact state mirrored is the next step's initial state.

Steps switch by time, at T_k (the default), or at the swing foot's touchdown as an exoskeleton
with sole sensors can: with `switch_on_contact` = f, once a fraction f of the step has elapsed the
swing sole carrying `TOUCHDOWN_LOAD` of the weight starts the next step (measured on 6 optima:
more falls than switching by time, docs/simulation.md). Where two
successive plans do not meet (the tasks differ: another step length, duration...), the joint
position reference is blended from where the previous plan ended to the new plan over the first
`blend` fraction of the new step (a smoothstep); joint velocities jump as planned (the impact).

The robot starts in the first plan's initial state: joints X_0[0], the base pose that puts the left
sole flat at the origin (Pinocchio forward kinematics of the planned joints), the planned base twist.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from gtl_pipeline.robots import talos
from gtl_pipeline.robots.legs_model import WalkingModel, base_pose_from_stance
from gtl_pipeline.robots.mirror import mirror_q

from .controller import JointTracker
from .model import SimModel

NJ = 12
FALL_HEIGHT = 0.55  # m: the pelvis below this height above the lower sole is a fall
FALL_TILT = 0.7  # rad: the pelvis z axis this far from the vertical is a fall
CONTACT_MIN_FORCE = 20.0  # N: a sole carrying less is not in contact (no CoP)
TOUCHDOWN_LOAD = 0.2  # fraction of the weight on the swing sole that counts as its touchdown
# m, simulate_walk's lift_assist as `gtl simulate` and runner.run_walk use it (chosen on seed 3's walks
# among 3, 5, 10 and 20 mm, tested on seeds 5, 6 and 7: docs/simulation.md, "The trailing sole at lift-off")
DEFAULT_LIFT_ASSIST = 0.010


class UnconvergedPlan(ValueError):
    """A step whose NLP solve did not converge was given to the executor (walk_plan.plan_walk
    replaces such steps; `execute_unconverged=True` runs them anyway, as a measurement of them)."""


@dataclass(frozen=True)
class PlannedStep:
    """One left-stance step to execute; see the module docstring."""

    tau: Mapping[str, float]
    X: np.ndarray  # [L_T, 24]
    T: float
    U: np.ndarray  # [L_T, 12] feed-forward torques
    base_v0: np.ndarray | None = None  # [6] planned base twist at t = 0 (base frame: v, omega)
    source: str = ""
    converged: bool | None = None  # the plan is an NLP solution (None: a raw prediction)
    # what walk_plan.plan_walk did (defaults: a step planned as asked)
    requested: Mapping[str, float] | None = None  # the task asked for, where the plan is another one's
    fallback: str = ""  # '' | 'continuation' | 'nearest alpha=...' | 'repeat' | 'none' | '...; transition failed'
    transition: bool = False  # a transition step: starts where the previous step ends, ends on its task's orbit

    def with_record(self, **kw) -> "PlannedStep":
        from dataclasses import replace

        return replace(self, **kw)

    @classmethod
    def from_step(cls, step, source: str = "") -> "PlannedStep":
        """From a `planner.Step` (its X, T, U and, where present, base motion)."""
        if step.U is None:
            raise ValueError("the step has no torques U: load the planner with its problem (outputs=True)")
        bv = None if not step.extras or "base_v" not in step.extras else np.asarray(step.extras["base_v"])[0]
        return cls(tau=dict(step.tau), X=np.asarray(step.X), T=float(step.T), U=np.asarray(step.U), base_v0=bv,
                   source=source, converged=bool(step.converged) if step.repaired else None)

    @classmethod
    def from_solution(cls, tau: Mapping[str, float], res, source: str = "optimum") -> "PlannedStep":
        """From a `SolveResult` of the problem's solver."""
        bv = np.asarray(res.extras["base_v"])[0] if "base_v" in (res.extras or {}) else None
        return cls(tau=dict(tau), X=np.asarray(res.X), T=float(res.T), U=np.asarray(res.U), base_v0=bv,
                   source=source, converged=bool(res.success))


def _mirrored(step: PlannedStep, odd: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    q, v, u = step.X[:, :NJ], step.X[:, NJ:2 * NJ], step.U
    if odd:
        q, v, u = mirror_q(q), mirror_q(v), mirror_q(u)
    return q, v, u


@dataclass
class WalkLog:
    """What one simulated walk did, sampled every `record_dt` (arrays over the samples)."""

    t: np.ndarray  # [n] s
    step_index: np.ndarray  # [n] the step executed
    q: np.ndarray  # [n, 12] measured joint positions
    v: np.ndarray  # [n, 12]
    q_ref: np.ndarray  # [n, 12] the tracked reference
    torque: np.ndarray  # [n, 12] commanded (clipped) torques
    saturated: np.ndarray  # [n] number of joints at their torque limit
    base_q: np.ndarray  # [n, 7] pelvis position + quaternion (x, y, z, qx, qy, qz, qw), world
    cop: np.ndarray  # [n, 2, 2] CoP of (left, right) sole in its sole frame (NaN: not in contact)
    normal_force: np.ndarray  # [n, 2] N
    stance: np.ndarray  # [n] 0 = left, 1 = right (the planned stance foot)
    steps: list[PlannedStep]
    step_start: np.ndarray  # [k] start time of each executed step
    fell: bool
    fall_time: float | None
    steps_completed: int
    desired_distance: float  # m, sum of the executed steps' lengths (footprints advance L per step)
    desired_time: float
    correction: np.ndarray | None = None  # [n, 12] balance feedback added to q_ref (zeros: joint tracking alone)
    joint_names: list[str] = field(default_factory=lambda: list(talos.LEG_JOINT_NAMES))


def initial_state(sim: SimModel, step: PlannedStep) -> tuple[np.ndarray, np.ndarray]:
    """(qpos, qvel) of MuJoCo for the first plan's initial state (left sole flat at the origin)."""
    import pinocchio as pin

    wm = WalkingModel(sim.pin_model)
    qj, vj = step.X[0, :NJ], step.X[0, NJ:2 * NJ]
    bq = base_pose_from_stance(wm, qj)  # xyz + quaternion xyzw
    qpos = np.zeros(sim.mj.nq)
    qpos[:3] = bq[:3]
    qpos[3:7] = [bq[6], bq[3], bq[4], bq[5]]  # MuJoCo: w, x, y, z
    qpos[sim.qadr] = qj
    qvel = np.zeros(sim.mj.nv)
    if step.base_v0 is not None:
        R = pin.Quaternion(bq[6], bq[3], bq[4], bq[5]).toRotationMatrix()
        qvel[:3] = R @ step.base_v0[:3]  # MuJoCo's free joint: linear velocity in the world frame
        qvel[3:6] = step.base_v0[3:6]  # angular velocity in the body frame (as Pinocchio's local twist)
    qvel[sim.vadr] = vj
    return qpos, qvel


def _sole_cops(sim: SimModel, data, mujoco) -> tuple[np.ndarray, np.ndarray]:
    """CoP (sole frame, x y) and normal force of each sole from MuJoCo's contact forces."""
    cop = np.full((2, 2), np.nan)
    fz = np.zeros(2)
    acc = np.zeros((2, 4))  # sum fz, sum fz*x, sum fz*y, sum fz*z (world)
    f6 = np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        for s, g in enumerate(sim.sole_geoms):
            if g in (c.geom1, c.geom2):
                mujoco.mj_contactForce(sim.mj, data, i, f6)
                fw = np.asarray(c.frame).reshape(3, 3).T @ f6[:3]
                n = abs(fw[2])
                acc[s] += [n, n * c.pos[0], n * c.pos[1], n * c.pos[2]]
    for s in range(2):
        fz[s] = acc[s, 0]
        if acc[s, 0] > CONTACT_MIN_FORCE:
            p = acc[s, 1:] / acc[s, 0]
            site = sim.sole_sites[s]
            R = data.site_xmat[site].reshape(3, 3)
            local = R.T @ (p - data.site_xpos[site])
            cop[s] = local[:2]
    return cop, fz


def simulate_walk(sim: SimModel, steps: list[PlannedStep], controller: JointTracker | None = None, *,
                  blend: float = 0.2, record_dt: float = 0.005, stop_on_fall: bool = True,
                  switch_on_contact: float | None = None, balance=None,
                  push: tuple[float, float, float, float] | None = None, late_touchdown: float = 0.0,
                  descent_speed: float = 0.15, transition: str = "position",
                  touchdown_load: float = TOUCHDOWN_LOAD, execute_unconverged: bool = False,
                  replan=None, velocity_blend: bool = False, lift_assist: float = 0.0) -> WalkLog:
    """Execute `steps` one after the other (mirrored on odd steps); see the module docstring.

    balance: a `balance.BalanceFeedback` whose joint-target corrections are added to the tracker's
    position targets at every physics step (None or inactive gains: joint tracking alone).
    push: (t0 [s], duration [s], fx, fy [N]): a horizontal force on the pelvis from t0 for duration
    (a disturbance, for tests of the feedback).
    late_touchdown: with `switch_on_contact`, a swing foot that has not landed at T keeps going for at
    most this long [s]: the references continue at the plan's final velocities and the swing sole
    descends at `descent_speed` [m/s] (through the swing leg's Jacobian) until it carries
    `TOUCHDOWN_LOAD` of the weight; then the next step starts (0: switch at T).
    transition: 'position' (default) blends only the joint positions over `blend` of the new step;
    'phase' blends each step in from the previous task's own next step (its periodic continuation,
    which meets where the last step ended) over the first `blend` of the phase: positions,
    velocities, torques and the phase rate (1/T_old -> 1/T_new) alike (no better on the tuning
    walks, docs/simulation.md).
    execute_unconverged: a step whose solve did not converge (converged False) raises
    `UnconvergedPlan` unless this is True (raw predictions, converged None, are executed).
    replan: a callable (k, state [24], step) -> PlannedStep | None, called as step k >= 1 starts with
    the measured joint state (positions, velocities) in that step's left-stance frame (mirrored on odd
    steps): a step it returns is executed instead of `step` from where the robot is, without the blend
    (`replan.StateReplanner`: the step re-solved from the measured state); None keeps `step`.
    velocity_blend: from step 1 on, the velocity reference starts at the measured joint velocities and
    reaches the plan's over the same `blend` window (a smoothstep), positions as planned: at the
    switch the plan's velocities jump by its plastic impact (2-3 rad/s on the new stance ankle's
    roll) while MuJoCo makes that impact a few ms later, and the damping term turns the difference
    into a torque spike (80 N m s/rad on that ankle). Measured: no fewer falls (docs/simulation.md).
    lift_assist [m]: the trailing sole's reference raised by this much early in every step (through
    the swing leg's Jacobian at the step's first sample, the sole's orientation kept): in over the
    first `LIFT_RAMP` of the step, held to `LIFT_HOLD`, out by `LIFT_END`, so that the landing is the
    plan's. The plans lift that sole by < 1 mm over the first 10% of a low-sway step, which MuJoCo's
    soft contact and the tracking error turn into a sole pushing on the floor (docs/simulation.md,
    "The trailing sole at lift-off"); 0: off."""
    import mujoco

    if not steps:
        raise ValueError("no steps to simulate")
    bad = [k for k, s in enumerate(steps) if s.converged is False]
    if bad and not execute_unconverged:
        raise UnconvergedPlan(f"steps {bad} of the walk are solves that did not converge: plan the walk with "
                              "simulation.walk_plan.plan_walk (it falls back), or pass execute_unconverged=True")
    controller = controller or JointTracker.default(sim)
    m = sim.mj
    controller.configure(sim)
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = initial_state(sim, steps[0])
    mujoco.mj_forward(m, d)
    dt = float(m.opt.timestep)
    every = max(1, int(round(record_dt / dt)))
    rec: dict[str, list] = {k: [] for k in ("t", "k", "q", "v", "qr", "u", "sat", "bq", "cop", "fz", "st", "dq")}
    if balance is not None and not balance.active:
        balance = None
    dq = np.zeros(NJ)
    t_global, fell, fall_time, prev_end, done = 0.0, False, None, None, 0
    starts = []
    desired_distance = desired_time = 0.0
    act = sim.act
    executed = list(steps)
    for k, step in enumerate(steps):
        replanned = False
        if replan is not None and k > 0:
            qm, vm = d.qpos[sim.qadr].copy(), d.qvel[sim.vadr].copy()
            if k % 2:
                qm, vm = mirror_q(qm), mirror_q(vm)
            new = replan(k, np.concatenate([qm, vm]), step)
            if new is not None:
                step, executed[k], replanned = new, new, True
        q_plan, v_plan, u_plan = _mirrored(step, odd=bool(k % 2))
        L = q_plan.shape[0]
        grid = np.arange(L)
        old = None
        if transition == "phase" and k > 0 and blend > 0 and not replanned:
            prev = executed[k - 1]
            old = _mirrored(prev, odd=bool(k % 2)) + (prev.T,)  # the previous task's own next step
        if old is None:
            n = max(1, int(round(step.T / dt)))
            s = np.arange(n) * dt / step.T * (L - 1)
            qr = np.stack([np.interp(s, grid, q_plan[:, j]) for j in range(NJ)], axis=1)
            vr = np.stack([np.interp(s, grid, v_plan[:, j]) for j in range(NJ)], axis=1)
            ur = np.stack([np.interp(s, grid, u_plan[:, j]) for j in range(NJ)], axis=1)
            ref_start = q_plan[0]
        else:
            qr, vr, ur, s = _phase_blend(old, (q_plan, v_plan, u_plan, step.T), dt, blend)
            n = len(qr)
            ref_start = qr[0].copy()
        if prev_end is not None and blend > 0 and not replanned:  # a replanned step starts where the robot is
            delta = prev_end - ref_start  # where the last step's reference ended vs where this one starts
            tb = blend * step.T
            b, db_dx = _smoothstep(np.arange(n) * dt / tb)
            qr = qr + (1 - b)[:, None] * delta
            vr = vr - (db_dx / tb)[:, None] * delta
        if velocity_blend and k > 0 and blend > 0:
            b, _ = _smoothstep(np.arange(n) * dt / (blend * step.T))
            vr = vr + (1 - b)[:, None] * (d.qvel[sim.vadr] - vr[0])[None, :]
        if lift_assist:
            from .balance import swing_descent

            up = -swing_descent(sim, q_plan[0], stance=k % 2)  # joint motion per m of sole rise
            p, dp = _lift_profile(np.arange(n) * dt / step.T)
            qr = qr + lift_assist * p[:, None] * up[None, :]
            vr = vr + lift_assist * (dp / step.T)[:, None] * up[None, :]
        n_plan = n
        if switch_on_contact is not None and late_touchdown > 0:
            from .balance import swing_descent

            n_ext = int(round(late_touchdown / dt))
            te = (np.arange(n_ext) + 1) * dt
            down = swing_descent(sim, q_plan[-1], stance=k % 2)  # joint motion per m of sole descent
            qr = np.vstack([qr, q_plan[-1] + np.outer(te, v_plan[-1]) + np.outer(descent_speed * te, down)])
            vr = np.vstack([vr, np.tile(v_plan[-1] + descent_speed * down, (n_ext, 1))])
            ur = np.vstack([ur, np.tile(u_plan[-1], (n_ext, 1))])
            n += n_ext
            s = np.concatenate([s, np.full(n_ext, L - 1.0)])
        ctrl = controller.controls(qr, vr, ur)
        if balance is not None:
            if old is None:
                ref = balance.prepare(q_plan, v_plan, stance=k % 2)
                sample = np.minimum(np.rint(s).astype(int), L - 1)
            else:  # the blended reference, every 5 ms: what the feedback compares the measurements with
                sub = np.arange(0, n, 5)
                ref = balance.prepare(qr[sub], vr[sub], stance=k % 2)
                sample = np.minimum(np.arange(n) // 5, len(sub) - 1)
        starts.append(t_global)
        swing = 1 - k % 2
        weight = sim.mass * 9.81
        i_end = n
        for i in range(n):
            if push is not None:
                tg = t_global + i * dt
                d.xfrc_applied[1, :2] = push[2:4] if push[0] <= tg < push[0] + push[1] else 0.0
            if balance is not None:
                dq = balance.correction(d, ref, int(sample[i]), i / n_plan, ur[i])
                d.ctrl[act] = ctrl[i] + dq
            else:
                d.ctrl[act] = ctrl[i]
            if i % every == 0:
                mujoco.mj_forward(m, d)  # actuator forces and contacts of this state, for the log
                cop, fz = _sole_cops(sim, d, mujoco)
                u = d.actuator_force[act].copy()
                rec["t"].append(t_global + i * dt)
                rec["k"].append(k)
                rec["q"].append(d.qpos[sim.qadr].copy())
                rec["v"].append(d.qvel[sim.vadr].copy())
                rec["qr"].append(qr[i].copy())
                rec["u"].append(u)
                rec["sat"].append(int(np.sum(np.abs(u) >= sim.tau_max - 1e-6)))
                bq = d.qpos[:7]
                rec["bq"].append(np.array([bq[0], bq[1], bq[2], bq[4], bq[5], bq[6], bq[3]]))
                rec["cop"].append(cop)
                rec["fz"].append(fz)
                rec["st"].append(k % 2)
                rec["dq"].append(dq.copy())
                if _fallen(sim, d):
                    fell, fall_time = True, t_global + i * dt
                    break
                if switch_on_contact is not None and i >= switch_on_contact * n_plan and fz[swing] > touchdown_load * weight:
                    i_end = i  # the swing foot carries weight: touchdown, the next step starts now
                    break
            mujoco.mj_step(m, d)
        if fell and stop_on_fall:
            break
        if i_end == n and n > n_plan:
            i_end = n - 1  # the extension ran out without a touchdown: switch anyway
        prev_end = q_plan[-1] if i_end == n else qr[i_end]  # where the reference was when the step ended
        if balance is not None:
            prev_end = prev_end + balance.carried(dq)  # the balance correction carries into the next step's blend
        t_global += i_end * dt
        done += 1
        desired_distance += _step_length(step.tau)
        desired_time += step.T
    arr = {k: np.asarray(v) for k, v in rec.items()}
    return WalkLog(t=arr["t"], step_index=arr["k"], q=arr["q"], v=arr["v"], q_ref=arr["qr"], torque=arr["u"],
                   saturated=arr["sat"], base_q=arr["bq"], cop=arr["cop"].reshape(-1, 2, 2),
                   normal_force=arr["fz"].reshape(-1, 2), stance=arr["st"], correction=arr["dq"].reshape(-1, NJ), steps=executed[:len(starts)],
                   step_start=np.asarray(starts), fell=fell, fall_time=fall_time, steps_completed=done,
                   desired_distance=desired_distance, desired_time=desired_time)


LIFT_RAMP, LIFT_HOLD, LIFT_END = 0.08, 0.3, 0.5  # fractions of the step (lift_assist)


def _smoothstep(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """3 x^2 - 2 x^3 of x clipped to [0, 1], and its derivative d/dx (0 outside (0, 1))."""
    x = np.clip(np.asarray(x, float), 0.0, 1.0)
    return 3 * x ** 2 - 2 * x ** 3, 6 * x * (1 - x)


def _lift_profile(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """lift_assist's profile over the step fraction s and its derivative d/ds: a smoothstep up over
    [0, LIFT_RAMP], 1 to LIFT_HOLD, a smoothstep down to 0 at LIFT_END."""
    s = np.asarray(s, float)
    up, d_up = _smoothstep(s / LIFT_RAMP)
    dn, d_dn = _smoothstep((s - LIFT_HOLD) / (LIFT_END - LIFT_HOLD))
    return up * (1 - dn), d_up / LIFT_RAMP * (1 - dn) - up * d_dn / (LIFT_END - LIFT_HOLD)


def _phase_blend(old, new, dt: float, blend: float):
    """References per physics step that start as the previous task's next step and end as the new
    plan: phase s in [0, 1] advances at (1 - b)/T_old + b/T_new, b = smoothstep(s / blend), and
    q = (1 - b) q_old(s) + b q_new(s), v its time derivative, u the same mix of torques.
    Returns (q [n, 12], v [n, 12], u [n, 12], s * (L - 1) [n])."""
    (q0, v0, u0, T0), (q1, v1, u1, T1) = old, new
    L = q1.shape[0]
    grid = np.linspace(0.0, 1.0, L)
    ss, bb, rates = [], [], []
    x = 0.0
    while x < 1.0 - 1e-12:
        z = min(x / blend, 1.0)
        b = z * z * (3 - 2 * z)
        rate = (1 - b) / T0 + b / T1
        ss.append(x)
        bb.append(b)
        rates.append(rate)
        x += dt * rate
    s, b, rate = np.array(ss), np.array(bb), np.array(rates)
    z = np.clip(s / blend, 0.0, 1.0)
    db_ds = np.where(s < blend, 6 * z * (1 - z) / blend, 0.0)

    def at(a):
        return np.stack([np.interp(s, grid, a[:, j]) for j in range(a.shape[1])], axis=1)

    qa, qb, va, vb, ua, ub = at(q0), at(q1), at(v0), at(v1), at(u0), at(u1)
    bc = b[:, None]
    q = (1 - bc) * qa + bc * qb
    v = (1 - bc) * va * (rate * T0)[:, None] + bc * vb * (rate * T1)[:, None] + (db_ds * rate)[:, None] * (qb - qa)
    u = (1 - bc) * ua + bc * ub
    return q, v, u, s * (L - 1)


def _step_length(tau: Mapping[str, float]) -> float:
    return float(tau.get("step_length", 0.0))


def _fallen(sim: SimModel, d) -> bool:
    base = d.xpos[1]
    R = d.xmat[1].reshape(3, 3)
    lowest = min(d.site_xpos[s][2] for s in sim.sole_sites)
    return bool(base[2] - lowest < FALL_HEIGHT or R[2, 2] < np.cos(FALL_TILT))
