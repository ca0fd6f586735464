"""Where a walking solve's linear algebra goes, and the Hessian levers that did not pay (a script, not a test).

    OMP_NUM_THREADS=1 python benchmarks/walk_kkt.py --kkt          # the KKT matrix at an optimum, factorised
    OMP_NUM_THREADS=1 python benchmarks/walk_kkt.py --hessians [--n 2]

--kkt: the Newton (KKT) matrix [[H + 1e-2 I, J^T], [J, -1e-8 I]] at a solved task's optimum, its
size and nonzeros, and the numeric factorisation time of CasADi's sparse linear solvers on it
(MUMPS, the one Ipopt uses here, against CasADi's own sparse LDL and QR): what an interior point
pays per iteration, whatever the backend.

--hessians: on the same cold starts, Ipopt + MUMPS with the SX graph and three Lagrangian Hessians:
* exact (the shipped choice);
* Gauss-Newton: the cost is a sum of squares (joint torques, posture, accelerations, jerk) plus the
  impact loss, so H = 2 J_r^T J_r + the impact term's Hessian, with every constraint's curvature
  dropped (the RNEA rows are the ones that matter);
* limited-memory quasi-Newton (Ipopt's L-BFGS).
Prints status, iterations and CPU s per task and start.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np
import yaml


def residuals(pb, tr):
    """The cost's squared terms as one vector r(w, tau): sum(r^2) + the impact loss = J / cost_scale."""
    import casadi as ca

    from gtl_pipeline.problems.talos_walk.morphology import F_SCALE

    o, N = pb.opts, pb.N
    V, tq, fns = pb._split(tr.w), pb.task_quantities(tr.tau), pb._functions()
    h, cs = tq["tn"]["duration"] / N, pb.cost_scale
    c_e, tr2 = float(o["effort_coefficient"]), float(o["torque_ref"]) ** 2
    ew, q_ref = ca.DM(pb.effort_weights()), ca.DM(pb.q_reference())
    R = []
    for k in range(N + 1):
        uk = fns["knot"](V["q"][:, k], V["v"][:, k], V["a"][:, k], V["vb"][:, k], V["ab"][:, k],
                         V["f"][:, k] * F_SCALE, tq["morph"], tq["gravity"])[3]
        sc = ca.sqrt(c_e * (0.5 if k in (0, N) else 1.0) * h / cs)
        R += [sc * uk * ew, sc * np.sqrt(float(o["posture_weight"]) * tr2) * (V["q"][:, k] - q_ref),
              sc * np.sqrt(float(o["accel_weight"]) * tr2) * V["a"][:, k]]
    R += [ca.sqrt(c_e * float(o["jerk_weight"]) * tr2 / h / cs) * (V["a"][:, k + 1] - V["a"][:, k]) for k in range(N)]
    return ca.vertcat(*R)


def kkt(pb, s, f, seed):
    import casadi as ca

    tr = s.tr
    tau = pb.task_space.sample(1, seed)[0]
    lbw, ubw, lbg, ubg = tr.bounds(tau)
    S = ca.nlpsol("kkt_solve", "ipopt", {"x": tr.w, "p": tr.tau, "f": f, "g": tr.g},
                  {"ipopt": {"print_level": 0, "sb": "yes", **pb.solver_defaults.get("ipopt", {})}, "print_time": False})
    res = S(x0=pb.initial_guess(tau), p=tau, lbx=lbw, ubx=ubw, lbg=lbg, ubg=ubg)
    lam = ca.SX.sym("lam", s.n_g)
    HJ = ca.Function("HJ", [tr.w, tr.tau, lam], [ca.tril(ca.hessian(f + ca.dot(lam, tr.g), tr.w)[0]),
                                                  ca.jacobian(tr.g, tr.w)])
    H, J = HJ(res["x"], tau, res["lam_g"])
    n, m = H.shape[0], J.shape[0]
    K = ca.blockcat([[H + ca.tril(H, False).T + 1e-2 * ca.DM.eye(n), J.T], [J, -1e-8 * ca.DM.eye(m)]])
    print(f"KKT at the optimum of task {seed}: {K.shape[0]} x {K.shape[1]}, {K.nnz()} nonzeros "
          f"({n} variables, {m} constraints; Hessian {H.nnz()} nonzeros in its lower triangle, Jacobian {J.nnz()})")
    for plugin in ("mumps", "ldl", "qr"):
        ls = ca.Linsol("ls", plugin, K.sparsity())
        ls.sfact(K)
        c0 = time.process_time()
        reps = 10
        for _ in range(reps):
            ls.nfact(K)
        print(f"  {plugin:6s} numeric factorisation {(time.process_time() - c0) / reps * 1e3:7.1f} ms CPU", flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--kkt", action="store_true")
    ap.add_argument("--hessians", action="store_true")
    ap.add_argument("--n", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", default="configs/talos_walk.yaml")
    a = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import casadi as ca

    from gtl_pipeline.problems.registry import make_problem

    sec = yaml.safe_load(open(a.config))["problem"]
    sec.setdefault("solver", {})["codegen"] = "off"  # user Hessians go through the SX graph here
    pb = make_problem(sec)
    s = pb.build()
    tr = s.tr
    f = tr.J / pb.cost_scale
    if a.kkt:
        kkt(pb, s, f, a.seed)
    if not a.hessians:
        return
    r = residuals(pb, tr)
    f_rest = f - ca.sumsqr(r)  # the impact loss
    sig, lg = ca.SX.sym("sig"), ca.SX.sym("lg", s.n_g)
    Jr = ca.jacobian(r, tr.w)
    H_gn = ca.triu(sig * (2 * ca.mtimes(Jr.T, Jr) + ca.hessian(f_rest, tr.w)[0]))
    hess_gn = ca.Function("hess_lag", [tr.w, tr.tau, sig, lg], [H_gn], ["x", "p", "lam_f", "lam_g"],
                          ["triu_hess_gamma_x_x"])
    nlp = {"x": tr.w, "p": tr.tau, "f": f, "g": tr.g}
    ip = {"print_level": 0, "sb": "yes", **pb.solver_defaults.get("ipopt", {}), **sec["solver"].get("options", {})}
    solvers = {
        "exact": ca.nlpsol("exact", "ipopt", nlp, {"ipopt": ip, "print_time": False}),
        "gauss-newton": ca.nlpsol("gn", "ipopt", nlp, {"ipopt": {**ip, "max_iter": 1000}, "print_time": False,
                                                        "hess_lag": hess_gn}),
        "l-bfgs": ca.nlpsol("lbfgs", "ipopt", nlp, {"ipopt": {**ip, "max_iter": 1000, "hessian_approximation":
                                                              "limited-memory"}, "print_time": False}),
    }
    for i, tau in enumerate(pb.task_space.sample(a.n, a.seed)):
        lbw, ubw, lbg, ubg = tr.bounds(tau)
        x0 = pb.initial_guess(tau)
        for name, S in solvers.items():
            c0 = time.process_time()
            res = S(x0=x0, p=tau, lbx=lbw, ubx=ubw, lbg=lbg, ubg=ubg)
            st = S.stats()
            print(f"task {i} {name:12s} {st['return_status']:28s} {st['iter_count']:4d} iterations "
                  f"{time.process_time() - c0:7.2f} CPU s  J/J0 {float(res['f']):.5f}", flush=True)


if __name__ == "__main__":
    main()
