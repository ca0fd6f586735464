"""The walking NLP as blocks: one knot kind (21 instances), one interval kind (20), one impact kind (1),
and two interior-point kinds (path rows, inverse-dynamics rows; one instance per interval and fraction).

The variable layout is the problem's (`TalosWalkProblem._split`): per knot q, v, a, base twist,
base acceleration, stance wrench; then T, the post-impact velocity and the impact impulse. Every
constraint of the step is an output of one block instance (a knot's dynamics, contact, pelvis and
swing-foot rows; an interval's collocation defects; the path and inverse-dynamics rows at points
between knots; the impact and periodicity), or a weighted sum over knots (the gait features imposed as means over the step).
Outputs a row does not use (the landing rows of an interior knot) are computed and dropped: one
knot kind means one compiled knot Hessian.

The rows come in the order of the earlier inlined transcription (knot by knot, the means, then
interval by interval), so the active-set report's groups read as before.

`transcribe(problem)` returns the problem's `Transcription` with `blocks` set: `blocks.sx()` is
the inlined SX graph (the reference evaluation), `blocks.compiled()` the compiled one.
"""
from __future__ import annotations

import math

import casadi as ca
import numpy as np

from gtl_pipeline.problems.base import Transcription
from gtl_pipeline.problems.blocks import BlockKind, BlockNLP
from gtl_pipeline.problems.schemes import get_scheme, sample_grid
from gtl_pipeline.robots import talos
from gtl_pipeline.robots.mirror import mirror_joints_casadi

from .points import interior_fractions
from .profile import corner_margin_profile, swing_profile

NJ = 12


def _segments(parts: list[tuple[str, ca.SX]]) -> tuple[ca.SX, dict[str, slice]]:
    segs, i = {}, 0
    for name, e in parts:
        n = e.numel()
        segs[name] = slice(i, i + n)
        i += n
    return ca.vertcat(*[ca.vec(e) for _, e in parts]), segs


def transcribe(pb) -> Transcription:
    from .morphology import F_SCALE, L_SCALE

    o, N = pb.opts, pb.N
    scheme = get_scheme(o["scheme"])
    var_T = not pb.gait16  # legacy8: T is a variable (h = T / N); gait16: h = duration / N is a parameter
    P_K = pb.PER_KNOT
    iT = (N + 1) * P_K
    w = ca.SX.sym("w", pb.n_w)
    tau = ca.SX.sym("tau", pb.task_space.m)
    tq = pb.task_quantities(tau)
    tn, morph, grav, up, fwd = tq["tn"], tq["morph"], tq["gravity"], tq["up"], tq["fwd"]
    nm = morph.numel()
    fns = pb._functions()
    lim = talos.joint_limits()
    tau_max = lim["tau_max"] * float(o["limit_margin"])
    cos_tilt = math.cos(float(o["max_pelvis_tilt"]))
    sin_yaw = math.sin(float(o["max_pelvis_yaw"]))
    roll_max = o.get("max_pelvis_roll")
    sin_roll = None if roll_max is None else math.sin(min(float(roll_max), math.pi / 2))
    sep = float(o["foot_separation"])
    c_e, tr2 = float(o["effort_coefficient"]), float(o["torque_ref"]) ** 2
    q_ref = ca.DM(pb.q_reference())
    pm = float(o["position_limit_margin"])
    q_lo, q_hi = lim["q_min"] + pm, lim["q_max"] - pm
    q_lo_m = q_lo.copy()
    q_lo_m[3] = max(q_lo_m[3], float(o["knee_min"]))  # the stance knee bound
    v_max = lim["v_max"] * float(o["limit_margin"])
    h_par = tn["duration"] / N if pb.gait16 else 0.0
    inf = np.inf

    def swing_rows(pr, cz, line, req):
        return [("clearance", pr[2] - req), ("corners", cz - line), ("separation", pr[1])]

    def pelvis_rows(Rb, up_vec):
        rows = [("tilt", ca.dot(Rb[6:9], up_vec) - cos_tilt), ("yaw", Rb[1])]
        # the z axis's lateral (world y) component: the sideways lean apart from the forward one (rows only where bounded)
        return rows + ([("roll", Rb[7])] if sin_roll is not None else [])

    # ---------------------------------------------------------------- knot kind
    z = ca.SX.sym("z", P_K + var_T)
    q, v, a, vb, ab = z[0:12], z[12:24], z[24:36], z[36:42], z[42:48]
    f = z[48:54] * F_SCALE
    pk = ca.SX.sym("pk", nm + 3 + 3 + 3 + 2 + 3 + 2 + 2)
    m_s, g_s, up_s, fwd_s = pk[0:nm], pk[nm:nm + 3], pk[nm + 3:nm + 6], pk[nm + 6:nm + 9]
    line_s, req_s = pk[nm + 9], pk[nm + 10]
    land_s = pk[nm + 11:nm + 14]
    td_s, rot_s, wtrap_s, h_s = pk[nm + 14], pk[nm + 15], pk[nm + 16], pk[nm + 17]
    h_k = z[P_K] / N if var_T else h_s
    base_rows, vl, al, uk, pr, Rr, cz, cvz, vr, Rb, pbase = fns["knot"](q, v, a, vb, ab, f, m_s, g_s)
    W = pb.wrench_constraints(f)
    parts = [("base_rows", base_rows), ("stance_velocity", vl), ("stance_acceleration", al), ("torque", uk),
             ("normal_force", f[2]), ("friction", W[0:4]), ("cop", W[4:8])]
    if W.numel() > 8:
        parts.append(("yaw_torque", W[8:10]))
    parts += pelvis_rows(Rb, up_s)
    parts += [("mean", ca.vertcat(ca.dot(pbase, up_s), ca.dot(Rb[6:9], fwd_s), pbase[1]))]
    parts += swing_rows(pr, cz, line_s, req_s)
    parts += [("lift", cvz), ("landing_position", pr - land_s), ("landing_orientation", ca.vertcat(Rr[2], Rr[5], Rr[1])),
              ("landing_speed", vr[0:3]), ("landing_angular_speed", vr[3:6])]
    if pb.gait16:
        parts += [("touchdown", vr[2] + td_s), ("pelvic_rotation", Rb[1] - rot_s)]
    c_knot, seg_k = _segments(parts)
    e_knot = ca.sumsqr(uk * ca.DM(pb.effort_weights())) + float(o["posture_weight"]) * tr2 * ca.sumsqr(q - q_ref) + \
        float(o["accel_weight"]) * tr2 * ca.sumsqr(a)
    f_knot = c_e * wtrap_s * h_k * e_knot / pb.cost_scale
    knot_kind = BlockKind("walk_knot", ca.Function("walk_knot", [z, pk], [f_knot, c_knot]), seg_k)

    # ---------------------------------------------------------------- interval kind: the collocation
    zi = ca.SX.sym("zi", 6 * NJ + var_T)
    q0, v0, a0, q1, v1, a1 = (zi[i * NJ:(i + 1) * NJ] for i in range(6))
    h_p = ca.SX.sym("h")
    h_i = zi[6 * NJ] / N if var_T else h_p
    dq, dv = scheme.defects(q0, v0, a0, q1, v1, a1, h_i)
    c_int, seg_i = _segments([("defect_q", dq), ("defect_v", dv)])
    f_int = c_e * float(o["jerk_weight"]) * tr2 * ca.sumsqr(a1 - a0) / h_i / pb.cost_scale
    int_kind = BlockKind("walk_interval", ca.Function("walk_interval", [zi, h_p], [f_int, c_int]), seg_i)

    # ---------------------------------------------------------------- interior-point kinds: rows between knots
    # at the fractions the options name (points.interior_fractions), the fraction a parameter, so that one
    # compiled kind serves every point: the swing-foot / pelvis / joint-range rows of the interpolant, and
    # its whole-body inverse dynamics (stance wrench, joint torques), the validator's quantities there.
    fr_path, fr_wrench, fr_torque = (interior_fractions(o[key]) for key in
                                     ("interior_points", "interior_wrench", "interior_torque"))
    fr_dyn = tuple(sorted(set(fr_wrench) | set(fr_torque)))
    fr_all = sorted(set(fr_path) | set(fr_dyn))
    pp = ca.SX.sym("pp", nm + 3 + 4)
    m_s, up_s, h_s, s_s, line_m, req_m = pp[0:nm], pp[nm:nm + 3], pp[nm + 3], pp[nm + 4], pp[nm + 5], pp[nm + 6]
    h_m = zi[6 * NJ] / N if var_T else h_s
    qm, vm_, am = scheme.interp(q0, v0, a0, q1, v1, a1, h_m, s_s)
    prm, czm, Rbm = fns["swing"](qm, m_s)
    c_path, seg_p = _segments([("q_mid", qm), ("v_mid", vm_)] + swing_rows(prm, czm, line_m, req_m) +
                              pelvis_rows(Rbm, up_s))
    path_kind = BlockKind("walk_interior_path", ca.Function("walk_interior_path", [zi, pp], [ca.SX(0), c_path]), seg_p)
    pd = ca.SX.sym("pd", nm + 3 + 2)
    m_s, g_s, h_s, s_s = pd[0:nm], pd[nm:nm + 3], pd[nm + 3], pd[nm + 4]
    h_m = zi[6 * NJ] / N if var_T else h_s
    qm, vm_, am = scheme.interp(q0, v0, a0, q1, v1, a1, h_m, s_s)
    _, _, um, fm = fns["sample"](qm, vm_, am, m_s, g_s)
    c_dyn, seg_d = _segments([("normal_force_mid", fm[2]), ("wrench_mid", pb.wrench_constraints(fm)), ("torque_mid", um)])
    dyn_kind = BlockKind("walk_interior_dynamics", ca.Function("walk_interior_dynamics", [zi, pd], [ca.SX(0), c_dyn]),
                         seg_d)

    # ---------------------------------------------------------------- impact kind (the last knot)
    ze = ca.SX.sym("ze", 4 * NJ + 6 + 18 + 6)
    qN, vN, q0e, v0e = (ze[i * NJ:(i + 1) * NJ] for i in range(4))
    vbN, vplus, lam = ze[48:54], ze[54:72], ze[72:78] * L_SCALE
    pe = ca.SX.sym("pe", nm)
    zero6, zero12 = ca.DM.zeros(6), ca.DM.zeros(NJ)
    vr_N = fns["knot"](qN, vN, zero12, vbN, zero6, zero6, pe, ca.DM([0, 0, -talos.GRAVITY]))[8]
    res, vrp = fns["impact"](qN, ca.vertcat(vbN, vN), vplus, lam, pe)
    Wl = pb.wrench_constraints(lam)
    parts = [("impact_dynamics", res), ("impact_sole_stops", vrp), ("impulse_normal", lam[2]),
             ("impulse_friction", Wl[0:4]), ("impulse_cop_yaw", Wl[4:]),
             ("periodicity", mirror_joints_casadi(qN) - q0e), ("impact_periodicity", mirror_joints_casadi(vplus[6:]) - v0e)]
    c_imp, seg_e = _segments(parts)
    e_imp = -0.5 * ca.dot(vr_N, lam)  # 1/2 dv^T M dv = -1/2 (J v-)^T Lambda (J v+ = 0)
    f_imp = float(o["impact_weight"]) * e_imp / pb.cost_scale
    imp_kind = BlockKind("walk_impact", ca.Function("walk_impact", [ze, pe], [f_imp, c_imp]), seg_e)

    # ---------------------------------------------------------------- instances
    nlp = BlockNLP(pb.n_w, tau)

    def knot_vars(k):
        idx = list(range(k * P_K, (k + 1) * P_K))
        return idx + ([iT] if var_T else [])

    td = tn["touchdown_speed"] if pb.gait16 else 0.0
    rot = ca.sin(tn["pelvic_rotation"]) if pb.gait16 else 0.0
    land = ca.vertcat(tq["L"], -tq["W"], tq["h"])
    kp = []
    warp = o["apex_warp"]
    for k in range(N + 1):
        line, req = swing_profile(k / N, tq["c"], tq["h"], tq["apex"], warp) if pb.gait16 else swing_profile(k / N, tq["c"])
        wtrap = 0.5 if k in (0, N) else 1.0
        kp.append(ca.vertcat(morph, grav, up, fwd, line, req, land, td, rot, wtrap, h_par))
    gk = nlp.add_group(knot_kind, [knot_vars(k) for k in range(N + 1)], kp)

    def ivars(k):
        s0, s1 = k * P_K, (k + 1) * P_K
        return list(range(s0, s0 + 3 * NJ)) + list(range(s1, s1 + 3 * NJ)) + ([iT] if var_T else [])

    gi = nlp.add_group(int_kind, [ivars(k) for k in range(N)], [h_par] * N)
    gp = gd = None  # the interior points, interval by interval, fraction by fraction
    if fr_path:
        pp_ = []
        for k in range(N):
            for fr in fr_path:
                s = (k + fr) / N
                line, req = swing_profile(s, tq["c"], tq["h"], tq["apex"], warp) if pb.gait16 else swing_profile(s, tq["c"])
                pp_.append(ca.vertcat(morph, up, h_par, fr, line, req))
        gp = nlp.add_group(path_kind, [ivars(k) for k in range(N) for _ in fr_path], pp_)
    if fr_dyn:
        gd = nlp.add_group(dyn_kind, [ivars(k) for k in range(N) for _ in fr_dyn],
                           [ca.vertcat(morph, grav, h_par, fr) for _ in range(N) for fr in fr_dyn])
    sN = N * P_K
    e_idx = (list(range(sN, sN + 24)) + list(range(0, 24)) + list(range(sN + 36, sN + 42)) +
             list(range(iT + 1, iT + 25)))
    # order of ze: qN, vN, q0, v0, vbN, vplus, lam
    ge = nlp.add_group(imp_kind, [e_idx], [morph])

    # ---------------------------------------------------------------- rows, in the earlier order
    wl = pb.wrench_constraints(ca.SX.sym("f", 6)).numel()
    cm = float(o.get("corner_margin", 0.0) or 0.0)
    mu_rows = float(o["min_normal_force"])
    vmax, wmax = float(o["max_landing_speed"]), float(o["max_landing_angular_speed"])
    for k in range(N + 1):
        R = lambda seg, lo, hi, name: nlp.rows(gk, k, seg, lo, hi, name)  # noqa: E731
        R("base_rows", 0, 0, "dynamics_base_rows")
        R("stance_velocity", 0, 0, "stance_sole_velocity")
        R("stance_acceleration", 0, 0, "stance_sole_acceleration")
        R("torque", -tau_max, tau_max, "torque_limit")
        R("normal_force", mu_rows, inf, "min_normal_force")
        R("friction", 0, inf, "friction")
        R("cop", 0, inf, "cop")
        if wl > 8:
            R("yaw_torque", 0, inf, "yaw_torque")
        R("tilt", 0, inf, "pelvis_tilt")
        R("yaw", -sin_yaw, sin_yaw, "pelvis_yaw")
        if sin_roll is not None:
            R("roll", -sin_roll, sin_roll, "pelvis_roll")
        if 0 < k < N:
            R("clearance", 0, inf, "clearance")
            R("corners", corner_margin_profile(k / N, cm), inf, "sole_corners_above_terrain")
            R("separation", -inf, -sep, "foot_separation")
        if k == 0:
            R("lift", 0, inf, "trailing_foot_lift")
        if k == N:
            R("landing_position", 0, 0, "landing_position")
            R("landing_orientation", 0, 0, "landing_orientation")
            R("landing_speed", -vmax, vmax, "landing_speed")
            R("landing_angular_speed", -wmax, wmax, "landing_angular_speed")
            if pb.gait16:
                R("touchdown", 0, inf if o["touchdown"] == "bound" else 0, "touchdown_speed")  # v_z >= -speed
                R("pelvic_rotation", 0, 0, "pelvic_rotation")
            E = lambda seg, lo, hi, name: nlp.rows(ge, 0, seg, lo, hi, name)  # noqa: E731
            E("impact_dynamics", 0, 0, "impact_dynamics")
            E("impact_sole_stops", 0, 0, "impact_sole_stops")
            E("impulse_normal", float(o["min_impulse"]), inf, "impulse_normal")
            E("impulse_friction", 0, inf, "impulse_friction")
            if o["impulse_cop"]:
                E("impulse_cop_yaw", 0, inf, "impulse_cop_yaw")
            E("periodicity", 0, 0, "periodicity")
            E("impact_periodicity", 0, 0, "impact_periodicity")
    if pb.gait16:  # gait features imposed as means over the step (trapezoid)
        m0 = knot_kind.seg("mean").start
        wq = [(0.5 if k in (0, N) else 1.0) / N for k in range(N + 1)]
        for j, (name, off) in enumerate((
                ("pelvis_height", -tn["pelvis_height"] * tq["straight_height"]),
                ("trunk_pitch", -ca.sin(tn["trunk_pitch"])),
                ("pelvis_sway", tn["pelvis_sway"] * tq["W"]))):
            nlp.sum_row([(gk, k, m0 + j, wq[k]) for k in range(N + 1)], 0, 0, name, offset=off)
    for k in range(N):
        R = lambda seg, lo, hi, name: nlp.rows(gi, k, seg, lo, hi, name)  # noqa: E731
        R("defect_q", 0, 0, "collocation")
        R("defect_v", 0, 0, "collocation")
        for fr in fr_all:  # between the knots: "<row>_midpoint" at 0.5, "<row>_interior" elsewhere
            where = "_midpoint" if fr == 0.5 else "_interior"
            if fr in fr_path:
                P = lambda seg, lo, hi, name: nlp.rows(gp, k * len(fr_path) + fr_path.index(fr), seg, lo, hi,  # noqa: E731
                                                       name + where)
                P("q_mid", q_lo_m, q_hi, "joint_position_limit")
                P("v_mid", -v_max, v_max, "joint_velocity_limit")
                P("clearance", 0, inf, "clearance")
                P("corners", corner_margin_profile((k + fr) / N, cm), inf, "sole_corners_above_terrain")
                P("separation", -inf, -sep, "foot_separation")
                P("tilt", 0, inf, "pelvis_tilt")
                P("yaw", -sin_yaw, sin_yaw, "pelvis_yaw")
                if sin_roll is not None:
                    P("roll", -sin_roll, sin_roll, "pelvis_roll")
            if fr in fr_dyn:
                D = lambda seg, lo, hi, name: nlp.rows(gd, k * len(fr_dyn) + fr_dyn.index(fr), seg, lo, hi,  # noqa: E731
                                                       name + where)
                if fr in fr_wrench:
                    D("normal_force_mid", mu_rows, inf, "min_normal_force")
                    D("wrench_mid", 0, inf, "wrench")
                if fr in fr_torque:
                    D("torque_mid", -tau_max, tau_max, "torque_limit")

    outputs = _outputs(pb, w, tau, tq, fns, scheme, nlp)
    knee_min = float(o["knee_min"])
    names = pb.task_space.names

    def bounds(tau_num):
        t = dict(zip(names, np.asarray(tau_num, float).ravel()))
        ql = np.tile(q_lo[:, None], (1, N + 1))
        ql[3, :] = np.maximum(ql[3, :], knee_min)  # stance (left) knee
        qh = np.tile(q_hi[:, None], (1, N + 1))
        vl_ = np.tile(-v_max[:, None], (1, N + 1))
        free = np.full((6, N + 1), inf)
        fl = np.full((6, N + 1), -inf)
        fl[2, :] = 0.0
        freej = np.full((NJ, N + 1), inf)
        T_lo, T_hi = pb.duration_bounds(t)
        lbw = pb._pack(ql, vl_, -freej, -free, -free, fl, T_lo, np.full(18, -inf), np.full(6, -inf))
        ubw = pb._pack(qh, -vl_, freej, free, free, free, T_hi, np.full(18, inf), np.full(6, inf))
        return lbw, ubw, lbg, ubg

    lbg, ubg = np.asarray(nlp.lbg), np.asarray(nlp.ubg)
    inlined = []  # the blocks inlined into one SX graph: the SX solver's NLP and the reference, made on first use

    def fg(i):
        if not inlined:
            inlined.extend(nlp.sx(w))
        return inlined[i]

    lazy = outputs.pop("lazy")
    return Transcription(w=w, g=None, J=None, tau=tau, bounds=bounds, blocks=nlp, U_samples=None,
                         constraint_groups=nlp.constraint_groups(),
                         bound_groups={"joint_position_limit": (q_lo, q_hi), "stance_knee_min": knee_min},
                         lazy={"g": lambda: fg(1), "J": lambda: fg(0) * pb.cost_scale, **lazy}, **outputs)


def _outputs(pb, w, tau, tq, fns, scheme, nlp: BlockNLP) -> dict:
    """The samples (X, U, extras) and the per-trajectory cost split, evaluated once per solve.

    `outputs` is an MX Function of (w, tau) that maps one per-sample Function (the interpolant and its
    whole-body inverse dynamics) over the L_T samples and one per-knot Function over the knots: nothing
    of the samples is expanded at build time. X_samples (the guidance term's) is SX: the interpolant
    only. The SX of the rest (U_samples, extras, scalars, cost_terms_fn) is made on first access, by
    evaluating `outputs` on SX."""
    from .morphology import F_SCALE, L_SCALE

    o, N, L_T = pb.opts, pb.N, pb.L_T
    P_K = pb.PER_KNOT
    iT = (N + 1) * P_K
    tn, morph, grav = tq["tn"], tq["morph"], tq["gravity"]
    nm = morph.numel()
    c_e, tr2 = float(o["effort_coefficient"]), float(o["torque_ref"]) ** 2
    q_ref = ca.DM(pb.q_reference())

    # one sample: (q, v, a) of knots k and k+1, the fraction s, h -> the interpolant and its inverse dynamics
    z0, z1 = ca.SX.sym("z0", 3 * NJ), ca.SX.sym("z1", 3 * NJ)
    s_, h_ = ca.SX.sym("s"), ca.SX.sym("h")
    m_s, g_s = ca.SX.sym("morph", nm), ca.SX.sym("grav", 3)
    qs, vs, As = scheme.interp(z0[0:NJ], z0[NJ:2 * NJ], z0[2 * NJ:], z1[0:NJ], z1[NJ:2 * NJ], z1[2 * NJ:], h_, s_)
    interp = ca.Function("walk_interp", [z0, z1, s_, h_], [ca.vertcat(qs, vs)])
    bq, bv, us, fs = fns["sample"](qs, vs, As, m_s, g_s)
    sample = ca.Function("walk_sample", [z0, z1, s_, h_, m_s, g_s], [ca.vertcat(qs, vs), bq, bv, us, fs])
    # one knot: the integrands of the cost split and the swing sole's twist (the impact loss at the last knot)
    zk = ca.SX.sym("zk", P_K)
    kout = fns["knot"](zk[0:12], zk[12:24], zk[24:36], zk[36:42], zk[42:48], zk[48:54] * F_SCALE, m_s, g_s)
    knot_terms = ca.Function("walk_knot_terms", [zk, m_s, g_s], [
        ca.sumsqr(kout[3] * ca.DM(pb.effort_weights())),  # per-joint motor constants
        ca.sumsqr(zk[0:12] - q_ref), ca.sumsqr(zk[24:36]), kout[8]])

    kk, sig = sample_grid(L_T, N)
    rows = list(range(3 * NJ))
    h_sx = (tn["duration"] if pb.gait16 else w[iT]) / N
    K_sx = ca.reshape(w[:iT], P_K, N + 1)
    X_samples = interp.map(L_T)(K_sx[rows, kk.tolist()], K_sx[rows, (kk + 1).tolist()], ca.DM(sig).T, h_sx).T
    task = ca.Function("walk_task", [w, tau], [morph, grav, h_sx])

    wm, tm = ca.MX.sym("w", pb.n_w), ca.MX.sym("tau", tau.numel())
    morph_m, grav_m, h = task(wm, tm)
    K = ca.reshape(wm[:iT], P_K, N + 1)
    lam = wm[iT + 19:iT + 25]
    e_u, e_post, e_acc, vr = knot_terms.map(N + 1)(K, morph_m, grav_m)  # [1, N+1] each, vr [6, N+1]
    e_imp = -0.5 * ca.dot(vr[:, N], lam * L_SCALE)
    # cumulative trapezoid over the knots: C[k] = h sum_{i<k} (e_i + e_i+1) / 2
    trap = np.zeros((N + 1, N + 1))
    cum = np.zeros((N, N + 1))
    for k in range(1, N + 1):
        trap[:k, k] += 0.5
        trap[1:k + 1, k] += 0.5
        cum[:k, k] = 1.0
    trap, cum = ca.DM(trap), ca.DM(cum)
    C_u = c_e * h * ca.mtimes(e_u, trap)
    C_p = c_e * float(o["posture_weight"]) * tr2 * h * ca.mtimes(e_post, trap)
    C_a = c_e * float(o["accel_weight"]) * tr2 * h * ca.mtimes(e_acc, trap)
    dA = K[24:36, 1:] - K[24:36, :N]
    C_j = c_e * float(o["jerk_weight"]) * tr2 * ca.mtimes(ca.sum1(dA * dA), cum) / h  # sum_k h ||(a_k+1 - a_k) / h||^2
    E_imp = float(o["impact_weight"]) * e_imp
    J_split = C_u[N] + E_imp + C_p[N] + C_a[N] + C_j[N]
    J = nlp.mx(wm, tm)[0] * pb.cost_scale  # the NLP's objective (tr.J), the same number as J_split
    x, bq, bv, us, fs = sample.map(L_T)(K[rows, kk.tolist()], K[rows, (kk + 1).tolist()], ca.DM(sig).T, h,
                                        morph_m, grav_m)
    extras = {"base_q": bq.T, "base_v": bv.T, "stance_wrench": fs.T}
    if o["store_cost_terms"]:
        S = np.zeros((N + 1, L_T))  # the cost so far at each sample: linear between the knots
        S[kk, np.arange(L_T)] = 1 - sig
        S[kk + 1, np.arange(L_T)] += sig
        S = ca.DM(S)
        cu, cp, ca_, cj = (ca.mtimes(C, S) for C in (C_u, C_p, C_a, C_j))
        ci = ca.horzcat(ca.MX(1, L_T - 1), E_imp)
        extras["cost_terms"] = ca.vertcat(cu, ci, cp, ca_, cj, cu + ci + cp + ca_ + cj).T
    split = (C_u[N], E_imp, C_p[N], C_a[N], C_j[N], J_split)
    names = ["X_samples", "T", "U_samples", "J", *[f"extra_{k}" for k in extras],
             *[f"scalar_{n}" for n in pb.scalar_names]]
    outputs = ca.Function("walk_outputs", [wm, tm], [x.T, wm[iT], us.T, J, *extras.values(), *split],
                          ["w", "tau"], names)

    memo = []

    def sx(name):  # the SX of one output, all of them made on the first call
        if not memo:
            memo.append(dict(zip(names, outputs(w, tau))))
        return memo[0][name]

    def cost_terms_fn():
        return ca.Function("cost_terms", [w, tau], [ca.vertcat(*[sx(f"scalar_{n}") for n in pb.scalar_names])])

    return {"X_samples": X_samples, "T": w[iT], "outputs": outputs,
            "lazy": {"U_samples": lambda: sx("U_samples"),
                     "extras": lambda: {k: sx(f"extra_{k}") for k in extras},
                     "scalars": lambda: {n: sx(f"scalar_{n}") for n in pb.scalar_names},
                     "cost_terms_fn": cost_terms_fn}}
