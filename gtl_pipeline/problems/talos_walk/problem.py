"""Periodic flat-foot walking of Talos' legs (12 joints), morphology in the task.

One single-support step: the LEFT foot is flat and fixed (world frame = left sole frame), the right
foot lifts from (-step_length, -step_width, 0), clears the ground and lands flat at
(+step_length, -step_width, 0) with a plastic 6D impact.  The post-impact state, mirrored
left/right, is the initial state (periodic gait).  See docs/walking.md for the formulation, the
constraints, the regularisers and the measured between-knot violations.

Transcription: trapezoidal collocation on ``knots`` intervals (N), free duration T in
[T_min, T_max].  Inverse-dynamics form: per knot the variables are the joint positions q, velocities
v and accelerations a (12 each), the base twist and spatial acceleration (6 + 6) and the stance
wrench (6); the base pose is the inverse of the left-leg forward kinematics (the stance sole is the
world origin by construction), the joint torques are the joint rows of the RNEA (explicit).
Equalities per knot: base rows of the RNEA = 0, stance-sole twist = 0, stance-sole acceleration = 0.
Impact: post-impact velocity v+ (18) and impulse (6) with M (v+ - v-) = J_R^T Lambda, J_R v+ = 0.
All task parameters (step_length, step_width, clearance, T_min, T_max, thigh_scale, shank_scale,
payload_mass) are NLP parameters or tau-dependent bounds: the NLP is built once.

Samples: X at L_T uniform times, consistent with the scheme: velocities piecewise linear between
knots, positions piecewise quadratic (their exact integral); U and the stance wrench are
interpolated linearly between knots; ``base_q``/``base_v`` are the stance-leg kinematics evaluated at
the interpolated joint samples.
"""
from __future__ import annotations

import math

import numpy as np

from gtl_pipeline.config import check
from gtl_pipeline.problems.base import Problem, TaskParameter, TaskSpace, Transcription, merge_options
from gtl_pipeline.robots import talos
from gtl_pipeline.robots.mirror import JOINT_PERM, JOINT_SIGNS, mirror_joints_casadi

NJ = 12
F_SCALE = 100.0  # stance wrench variables are in units of 100 N (N m)
L_SCALE = 10.0  # impact impulse variables are in units of 10 N s

DEFAULT_TASK_SPACE = {
    "step_length": TaskParameter("step_length", 0.05, 0.20, "m",
                                 "half stride: the swing sole goes from x = -step_length to +step_length"),
    "step_width": TaskParameter("step_width", 0.16, 0.24, "m", "lateral distance between the sole centres"),
    "clearance": TaskParameter("clearance", 0.02, 0.08, "m", "minimum swing sole height at mid-step"),
    "T_min": TaskParameter("T_min", 0.5, 0.9, "s", "lower bound of the step duration"),
    "T_max": TaskParameter("T_max", 0.7, 1.3, "s", "upper bound of the step duration"),
    "thigh_scale": TaskParameter("thigh_scale", 0.85, 1.15, "", "scale of the thigh (hip-knee) length"),
    "shank_scale": TaskParameter("shank_scale", 0.85, 1.15, "", "scale of the shank (knee-ankle) length"),
    "payload_mass": TaskParameter("payload_mass", 0.0, 20.0, "kg",
                                  "point mass on the pelvis at robots.talos.PAYLOAD_OFFSET"),
}
DEFAULT_RANGES = {
    "step_length": [0.06, 0.16], "step_width": [0.17, 0.22], "clearance": [0.03, 0.07],
    "T_min": [0.6, 0.7], "T_max": [0.9, 1.1], "thigh_scale": [0.9, 1.1], "shank_scale": [0.9, 1.1],
    "payload_mass": [0.0, 10.0],
}

OPTIONS = {
    "name": "talos_walk",
    "knots": 20,                 # number of collocation intervals N (N + 1 knot points)
    "L_T": 200,
    "task_space": None,
    "min_normal_force": 50.0,    # N, stance normal force lower bound
    "friction_mu": 0.6,          # friction pyramid coefficient (stance wrench and impact impulse)
    "cop_margin": 0.02,          # m, CoP stays this far inside the sole rectangle
    "knee_min": 0.2,             # rad, stance knee lower bound (no straight-knee singularity)
    "max_pelvis_tilt": 0.3,      # rad, angle between the pelvis z axis and the vertical
    "max_pelvis_yaw": 0.3,       # rad (as |sin| of the heading)
    "foot_separation": 0.14,     # m, swing sole centre stays at y <= -foot_separation (no foot collision)
    "max_landing_speed": 0.3,    # m/s per axis, swing sole linear velocity just before impact
    "max_landing_angular_speed": 1.0,  # rad/s per axis, swing sole angular velocity before impact
    "limit_margin": 0.97,        # fraction of the URDF velocity / torque limits used in the NLP
    "posture_weight": 0.1,       # posture regulariser towards half-sitting (see docs/walking.md)
    "torque_ref": 100.0,         # N m, scale converting the posture term to torque^2 units
    "accel_weight": 1e-4,        # tiny joint acceleration regulariser (N^2 m^2 s^4 / rad^2 units of torque_ref^2)
    "channel_scales": [0.2] * NJ + [1.5] * NJ,
    "T_scale": 0.1,
    "cost_scale": 1600.0,        # J0: nominal cost (measured median over the default task space, N^2 m^2 s)
    "ipopt": None,               # extra Ipopt options (override ipopt_options())
}


def _as_int(opts, key, lo, hi):
    v = opts[key]
    check(isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi, f"problem.{key}",
          f"must be an integer in [{lo}, {hi}], got {v!r}")
    return v


class TalosWalkProblem(Problem):
    name = "talos_walk"

    def __init__(self, config: dict | None = None):
        opts = merge_options(self.name, OPTIONS, config)
        check(opts["name"] == self.name, "problem.name", f"expected {self.name!r}")
        self.N = _as_int(opts, "knots", 4, 200)
        self.L_T = _as_int(opts, "L_T", 8, 4000)
        for key in ("min_normal_force", "friction_mu", "knee_min", "max_pelvis_tilt", "max_pelvis_yaw",
                    "foot_separation", "max_landing_speed", "max_landing_angular_speed", "torque_ref",
                    "T_scale", "cost_scale"):
            try:
                ok = float(opts[key]) > 0 and math.isfinite(float(opts[key]))
            except (TypeError, ValueError):
                ok = False
            check(ok, f"problem.{key}", f"must be a positive number, got {opts[key]!r}")
        for key in ("posture_weight", "accel_weight", "cop_margin"):
            check(isinstance(opts[key], (int, float)) and opts[key] >= 0, f"problem.{key}",
                  f"must be a number >= 0, got {opts[key]!r}")
        check(opts["cop_margin"] < min(talos.SOLE_HALF_LENGTH, talos.SOLE_HALF_WIDTH), "problem.cop_margin",
              "must be smaller than the sole half-width")
        check(0 < float(opts["limit_margin"]) <= 1, "problem.limit_margin", "must be in (0, 1]")
        cs = opts["channel_scales"]
        check(isinstance(cs, (list, tuple)) and len(cs) == 2 * NJ and all(float(s) > 0 for s in cs),
              "problem.channel_scales", f"must be {2 * NJ} positive numbers")
        check(opts["ipopt"] is None or isinstance(opts["ipopt"], dict), "problem.ipopt", "must be a mapping")
        ranges = dict(DEFAULT_RANGES)
        if opts["task_space"] is not None:
            check(isinstance(opts["task_space"], dict), "problem.task_space", "must be a mapping name -> [low, high]")
            ranges.update(opts["task_space"])
        self.task_space = TaskSpace.from_config(DEFAULT_TASK_SPACE, ranges, "problem.task_space")
        lo = dict(zip(self.task_space.names, self.task_space.low))
        hi = dict(zip(self.task_space.names, self.task_space.high))
        check(hi["T_min"] <= lo["T_max"], "problem.task_space.T_min",
              "every sampled T_min must be <= every sampled T_max (ranges overlap)")
        check(2 * talos.SOLE_HALF_WIDTH < lo["step_width"] and float(opts["foot_separation"]) < lo["step_width"],
              "problem.task_space.step_width", "must exceed the foot width and foot_separation")
        self.opts = opts
        self.state_names = list(talos.LEG_JOINT_NAMES) + [f"{n}_vel" for n in talos.LEG_JOINT_NAMES]
        self.control_names = [f"{n}_torque" for n in talos.LEG_JOINT_NAMES]
        self.channel_scales = np.asarray(cs, float)
        self.T_scale = float(opts["T_scale"])
        self.cost_scale = float(opts["cost_scale"])
        self.extra_names = {
            "base_q": ["base_x", "base_y", "base_z", "base_qx", "base_qy", "base_qz", "base_qw"],
            "base_v": ["base_vx", "base_vy", "base_vz", "base_wx", "base_wy", "base_wz"],
            "stance_wrench": ["fx", "fy", "fz", "tx", "ty", "tz"],
        }
        self._sym = None

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_sym"] = None
        return d

    # ------------------------------------------------------------------ layout
    PER_KNOT = 3 * NJ + 18  # q, v, a, vb, ab, f

    @property
    def n_w(self) -> int:
        return (self.N + 1) * self.PER_KNOT + 1 + 18 + 6

    def _split(self, w):
        import casadi as ca
        N, P = self.N, self.PER_KNOT
        K = ca.reshape(w[: (N + 1) * P], P, N + 1)
        i = (N + 1) * P
        return {
            "q": K[0:12, :], "v": K[12:24, :], "a": K[24:36, :], "vb": K[36:42, :], "ab": K[42:48, :],
            "f": K[48:54, :], "T": w[i], "vplus": w[i + 1: i + 19], "lam": w[i + 19: i + 25],
        }

    def _pack(self, q, v, a, vb, ab, f, T, vplus, lam) -> np.ndarray:
        K = np.vstack([q, v, a, vb, ab, f])  # [54, N+1]
        return np.concatenate([K.ravel(order="F"), [T], vplus, lam])

    def _sample_grid(self):
        s = np.linspace(0.0, 1.0, self.L_T) * self.N
        k = np.minimum(np.floor(s).astype(int), self.N - 1)
        return k, s - k

    def symbolic_model(self) -> SymbolicModel:
        from gtl_pipeline.robots.casadi_dynamics import SymbolicModel
        if self._sym is None:
            self._sym = SymbolicModel()
        return self._sym

    def q_reference(self) -> np.ndarray:
        """Half-sitting posture, symmetrised under the mirror map (the SRDF ankle rolls are not)."""
        q = talos.half_sitting()
        return 0.5 * (q + q[JOINT_PERM] * JOINT_SIGNS)

    def _functions(self) -> dict:
        """Per-knot / impact / per-sample CasADi Functions (called on SX slices: fast graph building)."""
        import casadi as ca
        from gtl_pipeline.robots.casadi_dynamics import cross, mv, rot_to_quat, se3_act_motion, se3_actinv_force, se3_inv, se3_mul
        sm = self.symbolic_model()
        LF, RF = talos.LEFT_SOLE_FRAME, talos.RIGHT_SOLE_FRAME
        hl, hw = talos.SOLE_HALF_LENGTH, talos.SOLE_HALF_WIDTH
        corners = [ca.DM([sx * hl, sy * hw, 0.0]) for sx in (-1, 1) for sy in (-1, 1)]
        q, v, a = ca.SX.sym("q", NJ), ca.SX.sym("v", NJ), ca.SX.sym("a", NJ)
        vb, ab, f, morph = ca.SX.sym("vb", 6), ca.SX.sym("ab", 6), ca.SX.sym("f", 6), ca.SX.sym("morph", 3)
        bMl = sm.relative_placement(q, LF, morph)
        oMb = se3_inv(bMl)  # the left sole at the origin
        vfull, afull = ca.vertcat(vb, v), ca.vertcat(ab, a)
        fp = sm.forward_pass(q, vfull, afull, morph, base=oMb, gravity=True)
        tau_all = sm.rnea(q, vfull, afull, morph, fext={LF: f}, base=oMb, fp=fp)
        vl, al = sm.frame_motion(fp, LF)
        al = al - ca.DM([0, 0, sm.gravity, 0, 0, 0])  # the forward pass starts from a_0 = -gravity
        jR, jMr = sm.frame_of(RF)
        oMr = se3_mul(fp[0][jR], jMr)
        vr, _ = sm.frame_motion(fp, RF)
        cz = ca.vertcat(*[(oMr[1] + mv(oMr[0], c))[2] for c in corners])
        cvz = ca.vertcat(*[(mv(oMr[0], vr[0:3] + cross(vr[3:6], c)))[2] for c in corners])
        Rb = oMb[0]
        knot = ca.Function("knot", [q, v, a, vb, ab, f, morph],
                           [tau_all[:6], vl, al, tau_all[6:], oMr[1], ca.vec(oMr[0]), cz, cvz, vr,
                            ca.vertcat(Rb[2, 2], Rb[1, 0])])
        vm, vp, lam = ca.SX.sym("vm", 18), ca.SX.sym("vp", 18), ca.SX.sym("lam", 6)
        fpi = sm.forward_pass(q, ca.DM.zeros(18), vp - vm, morph, base=oMb, gravity=False)
        res = sm.rnea(q, None, None, morph, fext={RF: lam}, base=oMb, fp=fpi)
        fpv = sm.forward_pass(q, vp, ca.DM.zeros(18), morph, base=oMb, gravity=False)
        impact = ca.Function("impact", [q, vm, vp, lam, morph], [res, sm.frame_motion(fpv, RF)[0]])
        # samples: whole-body inverse dynamics of the interpolated joint trajectory (q, v, a)
        ident = (ca.DM.eye(3), ca.DM.zeros(3))
        fpv = sm.forward_pass(q, ca.vertcat(ca.DM.zeros(6), v), ca.DM.zeros(18), morph, base=ident, gravity=False)
        bias, _ = sm.frame_motion(fpv, LF)
        vbs = se3_act_motion(bMl, (bias[0:3], bias[3:6]))
        vbs = -ca.vertcat(vbs[0], vbs[1])  # the stance sole does not move
        fp0 = sm.forward_pass(q, ca.vertcat(vbs, v), ca.vertcat(ca.DM.zeros(6), a), morph, base=oMb, gravity=False)
        _, drift = sm.frame_motion(fp0, LF)
        abs_ = se3_act_motion(bMl, (drift[0:3], drift[3:6]))
        abs_ = -ca.vertcat(abs_[0], abs_[1])  # ... nor accelerate
        vf, af = ca.vertcat(vbs, v), ca.vertcat(abs_, a)
        fp1 = sm.forward_pass(q, vf, af, morph, base=oMb, gravity=True)
        tb = sm.rnea(q, vf, af, morph, base=oMb, fp=fp1)[:6]
        fs = se3_actinv_force(bMl, (tb[0:3], tb[3:6]))  # base rows = bMl.act(f)
        fs = ca.vertcat(fs[0], fs[1])
        us = sm.rnea(q, vf, af, morph, fext={LF: fs}, base=oMb, fp=fp1)[6:]
        sample = ca.Function("sample", [q, v, a, morph],
                             [ca.vertcat(oMb[1], rot_to_quat(oMb[0])), vbs, us, fs])
        return {"knot": knot, "impact": impact, "sample": sample}

    # ------------------------------------------------------------------ transcription
    def transcribe(self) -> Transcription:
        import casadi as ca
        sm = self.symbolic_model()
        o = self.opts
        N = self.N
        LF, RF = talos.LEFT_SOLE_FRAME, talos.RIGHT_SOLE_FRAME
        hl, hw = talos.SOLE_HALF_LENGTH, talos.SOLE_HALF_WIDTH
        g0 = sm.gravity
        w = ca.SX.sym("w", self.n_w)
        tau = ca.SX.sym("tau", self.task_space.m)
        tn = {n: tau[i] for i, n in enumerate(self.task_space.names)}
        morph = ca.vertcat(tn["thigh_scale"], tn["shank_scale"], tn["payload_mass"])
        V = self._split(w)
        T = V["T"]
        h = T / N
        mu = float(o["friction_mu"])
        corners = [ca.DM([sx * hl, sy * hw, 0.0]) for sx in (-1, 1) for sy in (-1, 1)]

        g, lbg, ubg = [], [], []  # numeric bounds, except the tau-dependent ones below

        def add(expr, lo, hi):
            expr = ca.vec(expr)
            n = expr.numel()
            g.append(expr)
            lbg.append(np.broadcast_to(np.asarray(lo, float), (n,)).copy())
            ubg.append(np.broadcast_to(np.asarray(hi, float), (n,)).copy())

        lim = talos.joint_limits()
        tau_max = lim["tau_max"] * float(o["limit_margin"])
        cos_tilt = math.cos(float(o["max_pelvis_tilt"]))
        sin_yaw = math.sin(float(o["max_pelvis_yaw"]))

        fns = self._functions()
        u_knots = []
        q_ref = ca.DM(self.q_reference())
        J_u, J_post, J_acc = 0, 0, 0
        m_cop = float(o["cop_margin"])
        for k in range(N + 1):
            qk, vk, ak = V["q"][:, k], V["v"][:, k], V["a"][:, k]
            vb, ab, fk = V["vb"][:, k], V["ab"][:, k], V["f"][:, k] * F_SCALE
            base_rows, vl, al, uk, pr, Rr, cz, cvz, vr, Rb = fns["knot"](qk, vk, ak, vb, ab, fk, morph)
            u_knots.append(uk)
            add(base_rows, 0.0, 0.0)  # base rows of the RNEA (unactuated)
            add(vl, 0.0, 0.0)  # stance sole does not move
            add(al, 0.0, 0.0)  # ... nor accelerate
            add(uk, -tau_max, tau_max)
            # stance wrench: unilateral, friction pyramid, CoP inside the sole (linear in f)
            fx, fy, fz, tx, ty = fk[0], fk[1], fk[2], fk[3], fk[4]
            add(fz, o["min_normal_force"], np.inf)
            add(ca.vertcat(mu * fz - fx, mu * fz + fx, mu * fz - fy, mu * fz + fy,
                           (hw - m_cop) * fz - tx, (hw - m_cop) * fz + tx,
                           (hl - m_cop) * fz - ty, (hl - m_cop) * fz + ty), 0.0, np.inf)
            # pelvis orientation: tilt of its z axis, heading
            add(ca.vertcat(Rb[0] - cos_tilt, sin_yaw - Rb[1], sin_yaw + Rb[1]), 0.0, np.inf)
            if 0 < k < N:  # swing foot
                s = k / N
                prof = (4 * s * (1 - s)) ** 2
                add(pr[2] - tn["clearance"] * prof, 0.0, np.inf)  # clearance profile
                add(cz, 0.0, np.inf)  # no sole corner under the ground
                add(pr[1], -np.inf, -float(o["foot_separation"]))  # no foot collision
            if k == 0:  # the trailing foot lifts: no sole corner moves down at lift-off
                add(cvz, 0.0, np.inf)
            if k == N:
                # flat landing at (+L, -W, 0) (6 equalities; the initial footprint follows by periodicity)
                add(pr - ca.vertcat(tn["step_length"], -tn["step_width"], 0), 0.0, 0.0)
                add(ca.vertcat(Rr[2], Rr[5], Rr[1]), 0.0, 0.0)  # R[2,0], R[2,1], R[1,0] (column-major)
                vmax, wmax = float(o["max_landing_speed"]), float(o["max_landing_angular_speed"])
                add(vr[0:3], -vmax, vmax)
                add(vr[3:6], -wmax, wmax)
                # plastic impact of the right sole
                vplus, lam = V["vplus"], V["lam"] * L_SCALE
                res, vrp = fns["impact"](qk, ca.vertcat(vb, vk), vplus, lam, morph)
                add(res, 0.0, 0.0)
                add(vrp, 0.0, 0.0)
                add(ca.vertcat(lam[2], mu * lam[2] - lam[0], mu * lam[2] + lam[0],
                               mu * lam[2] - lam[1], mu * lam[2] + lam[1]), 0.0, np.inf)
                # periodicity: mirrored post-impact state = initial state
                add(mirror_joints_casadi(qk) - V["q"][:, 0], 0.0, 0.0)
                add(mirror_joints_casadi(vplus[6:]) - V["v"][:, 0], 0.0, 0.0)
            wq = 0.5 if k in (0, N) else 1.0
            J_u += wq * h * ca.sumsqr(uk)
            J_post += wq * h * ca.sumsqr(qk - q_ref)
            J_acc += wq * h * ca.sumsqr(ak)
        # collocation (trapezoidal)
        for k in range(N):
            add(V["q"][:, k + 1] - V["q"][:, k] - h / 2 * (V["v"][:, k] + V["v"][:, k + 1]), 0.0, 0.0)
            add(V["v"][:, k + 1] - V["v"][:, k] - h / 2 * (V["a"][:, k] + V["a"][:, k + 1]), 0.0, 0.0)
        tr2 = float(o["torque_ref"]) ** 2
        J = J_u + float(o["posture_weight"]) * tr2 * J_post + float(o["accel_weight"]) * tr2 * J_acc
        g = ca.vertcat(*g)
        lbg_c, ubg_c = np.concatenate(lbg), np.concatenate(ubg)

        # ---- samples
        kk, sig = self._sample_grid()
        Q, Vv = V["q"], V["v"]
        X_rows, U_rows, F_rows, BQ_rows, BV_rows = [], [], [], [], []
        U = ca.horzcat(*u_knots)
        for k, s in zip(kk, sig):
            qs = Q[:, k] + h * (s * Vv[:, k] + s * s / 2 * (Vv[:, k + 1] - Vv[:, k]))
            vs = Vv[:, k] + s * (Vv[:, k + 1] - Vv[:, k])
            As = (Vv[:, k + 1] - Vv[:, k]) / h  # = (a_k + a_k+1) / 2: the interpolant's acceleration
            X_rows.append(ca.vertcat(qs, vs).T)
            bq, bv, us, fs = fns["sample"](qs, vs, As, morph)
            BQ_rows.append(bq.T)
            BV_rows.append(bv.T)
            U_rows.append(us.T)
            F_rows.append(fs.T)
        extras = {"base_q": ca.vertcat(*BQ_rows), "base_v": ca.vertcat(*BV_rows), "stance_wrench": ca.vertcat(*F_rows)}
        X_samples, U_samples = ca.vertcat(*X_rows), ca.vertcat(*U_rows)

        q_lo, q_hi = lim["q_min"].copy(), lim["q_max"].copy()
        knee_min = float(o["knee_min"])
        v_max = lim["v_max"] * float(o["limit_margin"])
        names = self.task_space.names
        n_w = self.n_w

        def bounds(tau_num):
            t = dict(zip(names, np.asarray(tau_num, float).ravel()))
            inf = np.inf
            ql = np.tile(q_lo[:, None], (1, N + 1))
            ql[3, :] = np.maximum(ql[3, :], knee_min)  # stance (left) knee
            qh = np.tile(q_hi[:, None], (1, N + 1))
            vl = np.tile(-v_max[:, None], (1, N + 1))
            free = np.full((6, N + 1), inf)
            fl = np.full((6, N + 1), -inf)
            fl[2, :] = 0.0
            freej = np.full((NJ, N + 1), inf)
            lbw = self._pack(ql, vl, -freej, -free, -free, fl, t["T_min"], np.full(18, -inf), np.full(6, -inf))
            ubw = self._pack(qh, -vl, freej, free, free, free, t["T_max"], np.full(18, inf), np.full(6, inf))
            assert lbw.size == n_w
            return lbw, ubw, lbg_c, ubg_c

        return Transcription(w=w, g=g, J=J, tau=tau, X_samples=X_samples, T=T, U_samples=U_samples,
                             bounds=bounds, extras=extras)

    # ------------------------------------------------------------------ guesses
    def initial_guess(self, tau) -> np.ndarray:
        """Half-sitting at every knot, at rest, the stance foot carrying the weight."""
        t = self.task_space.as_dict(tau)
        N = self.N
        q = np.tile(self.q_reference()[:, None], (1, N + 1))
        z = np.zeros((NJ, N + 1))
        z6 = np.zeros((6, N + 1))
        f = z6.copy()
        f[2, :] = (self.symbolic_model().total_mass_default + t["payload_mass"]) * talos.GRAVITY / F_SCALE
        T = 0.5 * (t["T_min"] + t["T_max"])
        return self._pack(q, z, z, z6, z6, f, T, np.zeros(18), np.zeros(6))

    def guess_from_trajectory(self, tau, X, T) -> np.ndarray:
        """Resample an L_T-sample trajectory on the knots (accelerations by differentiation)."""
        import casadi as ca
        t = self.task_space.as_dict(tau)
        T = float(np.clip(T, t["T_min"], t["T_max"]))
        X = np.asarray(X, float)
        s = np.linspace(0, 1, X.shape[0])
        sk = np.linspace(0, 1, self.N + 1)
        Xk = np.stack([np.interp(sk, s, X[:, i]) for i in range(X.shape[1])])
        q, v = Xk[:NJ], Xk[NJ:]
        a = np.gradient(v, sk * T, axis=1)
        w0 = self.initial_guess(tau)
        V = self._split(ca.DM(w0))
        z6 = np.asarray(V["vb"])
        f = np.asarray(V["f"])
        vplus = np.concatenate([np.zeros(6), X[0, NJ:][JOINT_PERM] * JOINT_SIGNS])
        return self._pack(q, v, a, z6, z6, f, T, vplus, np.zeros(6))

    def ipopt_options(self) -> dict:
        opts = {"max_iter": 500, "tol": 1e-6, "acceptable_tol": 1e-4, "acceptable_iter": 5,
                "mumps_pivot_order": 5, "linear_solver": "mumps"}
        opts.update(self.opts.get("ipopt") or {})
        return opts
