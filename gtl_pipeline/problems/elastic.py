"""The elastic feasibility problem of a built ProblemSolver: how far from feasible a task is.

For a task tau the original NLP's constraint rows lbg <= g(w) <= ubg are made elastic:

    min_{w, s+, s-}  sum_i (s+_i + s-_i) / scale_i
    s.t.             lbg <= g(w, tau) + s+ - s- <= ubg,   s+, s- >= 0,   lbw <= w <= ubw (hard)

Its optimum is the least (scaled, L1) violation of the constraint rows that a point of the variable
box reaches from the given start: zero (to Ipopt's tolerance) where the task is feasible near there,
positive where it is not. It is always feasible (any w in the box with the slacks equal to its
violation), so Ipopt ends it with a converged status rather than a restoration heuristic; it is a
local minimum of the violation, so a positive value is a measured local verdict with a number
attached (a stationary point of the L1 infeasibility), not a global proof.

Variable bounds stay hard: they are simple boxes (joint ranges, a one-sided normal force, the
duration's bounds) that Ipopt keeps satisfied at every iterate of the original NLP too, so the
elastic problem has a feasible point whenever the box is non-empty (`box_violation` checks that).
Relaxing them would let the violation be "paid" in joint-limit overruns that no trajectory can
use. A slack a row cannot use (s+ of a row without a lower bound, s- of one without an upper
bound) is fixed at 0 (Ipopt removes fixed variables).

Row scales: the rows are in mixed units (N, N m, m, rad, rad/s, cos of a tilt), so each row i is
divided by scale_i = max(1, ||grad_w g_i||_inf / 100), its gradient at the cold guess of the centre
of the task space: Ipopt's own gradient-based scaling (nlp_scaling_max_gradient = 100), computed once
per solver so that violations of different tasks are on one scale. A violation v of a row of
gradient <= 100 is v in the row's own unit; the reported per-group values come both scaled and raw.

Evaluation: where the solver is compiled (problems/blocks.py), the elastic NLP reuses the
original NLP's compiled jac_g and hess_lag (the objective is linear, so the Lagrangian's Hessian is
the constraints' part, sigma = 0) and appends the slack columns [I, -I] as constants: nothing is
generated or compiled again. The SX route (codegen off, the swing-up) inlines g once more into an
SX graph with 2 n_g more variables (the original SX solver's cost of building its NLP, once).
Built once per solver and kept in a weak dictionary keyed by it (`elastic_problem`).
"""
from __future__ import annotations

import math
import time
import weakref
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from gtl_pipeline.problems.backends import BACKENDS

MAX_GRADIENT = 100.0  # Ipopt's nlp_scaling_max_gradient default: rows whose gradient exceeds it are scaled down
# Ipopt options of the elastic solve over the solver's own (problems/backends.py)
# (no infeasibility heuristics: it is feasible by construction; the fixed slacks removed; an adaptive
# barrier: with the monotone one, from a feasible start, feasible tasks ended 'acceptable' at ~5e-5,
# adaptive at 1e-10..1e-9 in 11 iterations, and the corner's violation the same, benchmarks/elastic_verdict.py)
ELASTIC_IPOPT = {"expect_infeasible_problem": "no", "fixed_variable_treatment": "make_parameter",
                 "mu_strategy": "adaptive"}
_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


@dataclass
class ElasticResult:
    """The least violation found from one start, and where."""

    violation: float  # scaled inf-norm of the constraint violation at the elastic point
    l1: float  # the elastic objective there: sum of the scaled violations
    groups: dict[str, float]  # constraint group -> its scaled inf-norm violation
    raw: dict[str, float]  # constraint group -> its largest violation in the rows' own units
    w: np.ndarray  # the elastic point (inside the variable box)
    status: str
    iterations: int
    solve_time_s: float  # CPU
    wall_time_s: float
    start: str  # what it started from
    start_violation: float = math.nan  # the scaled inf-norm violation of the start
    box_violation: float = 0.0  # > 0: the variable box itself is empty somewhere (lbw > ubw)
    worst_group: str | None = field(default=None)

    @property
    def converged(self) -> bool:
        """The elastic NLP ended at a (local) minimum of the violation, not at a limit or an error."""
        return self.status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")

    def violated(self, tol: float) -> list[str]:
        """The groups whose scaled violation stays above tol, worst first."""
        return [g for g, v in sorted(self.groups.items(), key=lambda kv: -kv[1]) if v > tol]


class ElasticProblem:
    """The elastic NLP of one solver (built once), its row scales and constraint groups."""

    def __init__(self, solver):
        self.solver = weakref.proxy(solver)
        tr, pb = solver.tr, solver.problem
        n_w, n_g = solver.n_w, solver.n_g
        self.n_w, self.n_g = n_w, n_g
        self.n_tau = int(tr.tau.numel())
        self.mode = solver.mode
        t0 = time.perf_counter()
        self._nlp, self._derivs, self._g, self._jac = self._build(solver)
        spec = solver.spec
        # Ipopt whatever the backend (the elastic NLP has no stage structure for fatrop), with the
        # problem's Ipopt defaults and, where the backend is Ipopt, the config's options
        self._user = dict(spec["options"]) if spec["backend"] == "ipopt" else {}
        self._wall = (getattr(pb, "opts", None) or {}).get("solve_time_limit_s")
        self._defaults = pb.solver_defaults.get("ipopt", {})
        self._nlpsols: dict = {}
        self.nlpsol = self._nlpsol(None)
        # constraint groups: rows by name (a name's runs anywhere in g are one group)
        runs = list(tr.constraint_groups) or [("constraints", 0, n_g)]
        names: list[str] = []
        rows: dict[str, list[np.ndarray]] = {}
        for name, a, b in runs:
            if name not in rows:
                names.append(name)
                rows[name] = []
            rows[name].append(np.arange(a, b))
        self.group_names = names
        self.group_rows = {n: np.concatenate(rows[n]) for n in names}
        self.row_group = np.empty(n_g, dtype=np.int64)
        for gi, n in enumerate(names):
            self.row_group[self.group_rows[n]] = gi
        self.scales = self._scales(solver)
        self.build_time_s = time.perf_counter() - t0

    # ------------------------------------------------------------------ building
    def _build(self, solver):
        tr = solver.tr
        n_w, n_g, n_tau = self.n_w, self.n_g, self.n_tau
        if solver.mode == "compiled":
            comp = tr.blocks.compiled()
            o, base = comp["options"], comp["nlp"]
            X, P = ca.MX.sym("x", n_w + 2 * n_g), ca.MX.sym("p", n_tau + n_g)
            w, sp, sm = X[:n_w], X[n_w:n_w + n_g], X[n_w + n_g:]
            tau, c = P[:n_tau], P[n_tau:]
            g_fn = ca.Function("elastic_g0", [base["x"], base["p"]], [base["g"]])
            g0, J0 = o["jac_g"](w, tau)
            lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", n_g)
            H0 = o["hess_lag"](w, tau, 0, lam_g)  # the objective is linear: the constraints' curvature only
            eye = ca.MX(ca.DM.eye(n_g))
            f = ca.dot(c, sp + sm)
            g = g_fn(w, tau) + sp - sm  # the NLP's g: the value units only (CasADi differentiates it once)
            J = ca.horzcat(J0, eye, -eye)
            H = ca.diagcat(H0, ca.MX(2 * n_g, 2 * n_g))
            grad = ca.vertcat(ca.MX.zeros(n_w), c, c)
            derivs = {
                "grad_f": ca.Function("grad_f", [X, P], [f, grad], ["x", "p"], ["f", "grad_f_x"]),
                "jac_g": ca.Function("jac_g", [X, P], [g0 + sp - sm, J], ["x", "p"], ["g", "jac_g_x"]),
                "hess_lag": ca.Function("hess_lag", [X, P, lam_f, lam_g], [H], ["x", "p", "lam_f", "lam_g"],
                                        ["triu_hess_gamma_x_x"]),
            }
            nlp = {"x": X, "p": P, "f": f, "g": g}
            jac_fn = ca.Function("elastic_jac0", [base["x"], base["p"]], [o["jac_g"](base["x"], base["p"])[1]])
            return nlp, derivs, g_fn, jac_fn
        sp, sm = ca.SX.sym("sp", n_g), ca.SX.sym("sm", n_g)
        c = ca.SX.sym("c", n_g)
        g0 = tr.g
        nlp = {"x": ca.vertcat(tr.w, sp, sm), "p": ca.vertcat(tr.tau, c), "f": ca.dot(c, sp + sm), "g": g0 + sp - sm}
        g_fn = ca.Function("elastic_g0", [tr.w, tr.tau], [g0])
        jac_fn = ca.Function("elastic_jac0", [tr.w, tr.tau], [ca.jacobian(g0, tr.w)])
        return nlp, {}, g_fn, jac_fn

    def _scales(self, solver) -> np.ndarray:
        """max(1, ||grad g_i||_inf / MAX_GRADIENT) at the cold guess of the task space's centre."""
        ts = solver.problem.task_space
        tau = 0.5 * (np.asarray(ts.low, float) + np.asarray(ts.high, float))
        w0 = np.asarray(solver.problem.initial_guess(tau), float)
        Jd = ca.DM(self._jac(w0, tau))
        rows = np.asarray(Jd.sparsity().get_triplet()[0], dtype=np.int64)
        vals = np.abs(np.asarray(Jd.nonzeros(), float))
        norm = np.zeros(self.n_g)
        np.maximum.at(norm, rows, vals)
        norm[~np.isfinite(norm)] = MAX_GRADIENT
        return np.maximum(1.0, norm / MAX_GRADIENT)

    # ------------------------------------------------------------------ evaluation
    def g(self, w, tau) -> np.ndarray:
        return np.asarray(self._g(np.asarray(w, float), np.asarray(tau, float))).ravel()

    def row_violation(self, w, tau, bounds=None) -> np.ndarray:
        """Per row: how far g(w) is outside [lbg, ubg] (0 inside), in the row's own unit."""
        _, _, lbg, ubg = self.solver.tr.bounds(tau) if bounds is None else bounds
        gv = self.g(w, tau)
        with np.errstate(invalid="ignore"):
            v = np.maximum(np.maximum(np.asarray(lbg) - gv, gv - np.asarray(ubg)), 0.0)
        return np.where(np.isfinite(gv), v, np.inf)

    def violation(self, w, tau, bounds=None) -> float:
        """Scaled inf-norm of the constraint violation of a point (inf where g is not finite)."""
        if w is None or not np.all(np.isfinite(w)):
            return math.inf
        v = self.row_violation(w, tau, bounds) / self.scales
        return float(v.max()) if v.size else 0.0

    def group_violations(self, v_raw: np.ndarray) -> tuple[dict[str, float], dict[str, float]]:
        scaled = v_raw / self.scales
        out_s, out_r = {}, {}
        for n in self.group_names:
            r = self.group_rows[n]
            out_s[n] = float(scaled[r].max()) if r.size else 0.0
            out_r[n] = float(v_raw[r].max()) if r.size else 0.0
        return out_s, out_r

    def solve(self, tau, w0=None, start: str = "cold", max_iter: int | None = None,
              bounds: tuple | None = None) -> ElasticResult:
        """The elastic NLP from w0 (default the problem's cold guess), projected into the box, the
        slacks starting at w0's violation."""
        pb = self.solver.problem
        tau = np.asarray(tau, float).ravel()
        lbw, ubw, lbg, ubg = self.solver.tr.bounds(tau) if bounds is None else bounds
        lbw, ubw, lbg, ubg = (np.asarray(a, float) for a in (lbw, ubw, lbg, ubg))
        box = float(np.max(np.maximum(lbw - ubw, 0.0), initial=0.0))
        if w0 is None:
            w0, start = pb.initial_guess(tau), "cold"
        w0 = np.clip(np.asarray(w0, float), np.minimum(lbw, ubw), np.maximum(lbw, ubw))
        gv = self.g(w0, tau)
        if not np.all(np.isfinite(gv)):  # a start the model cannot evaluate: from the cold guess instead
            w0, start = np.clip(pb.initial_guess(tau), np.minimum(lbw, ubw), np.maximum(lbw, ubw)), "cold"
            gv = self.g(w0, tau)
        start_violation = self.violation(w0, tau, (lbw, ubw, lbg, ubg))
        sp0 = np.maximum(lbg - gv, 0.0)
        sm0 = np.maximum(gv - ubg, 0.0)
        sp0[~np.isfinite(sp0)] = 0.0
        sm0[~np.isfinite(sm0)] = 0.0
        ub_sp = np.where(np.isfinite(lbg), np.inf, 0.0)  # a row without a lower bound cannot use s+
        ub_sm = np.where(np.isfinite(ubg), np.inf, 0.0)
        args = {"x0": np.concatenate([w0, sp0, sm0]), "p": np.concatenate([tau, 1.0 / self.scales]),
                "lbx": np.concatenate([np.minimum(lbw, ubw), np.zeros(2 * self.n_g)]),
                "ubx": np.concatenate([np.maximum(lbw, ubw), ub_sp, ub_sm]), "lbg": lbg, "ubg": ubg}
        solver = self._nlpsol(None if max_iter is None else int(max_iter))
        c0, t0 = time.process_time(), time.perf_counter()
        try:
            sol = solver(**args)
            stats = solver.stats()
            status, iters = str(stats.get("return_status", "unknown")), int(stats.get("iter_count", -1))
            w = np.asarray(sol["x"]).ravel()[:self.n_w]
        except RuntimeError as exc:  # an evaluation error: the start's own violation is what is known
            status, iters, w = f"Exception: {exc}".splitlines()[0][:200], -1, w0
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
        v_raw = self.row_violation(w, tau, (lbw, ubw, lbg, ubg))
        groups, raw = self.group_violations(v_raw)
        scaled = v_raw / self.scales
        worst = self.group_names[int(self.row_group[int(np.argmax(scaled))])] if scaled.size else None
        viol = float(scaled.max()) if scaled.size else 0.0
        return ElasticResult(violation=max(viol, box), l1=float(np.sum(scaled)), groups=groups, raw=raw, w=w,
                             status=status, iterations=iters, solve_time_s=cpu, wall_time_s=wall, start=start,
                             start_violation=start_violation, box_violation=box,
                             worst_group=worst if viol > 0 else None)

    def _nlpsol(self, max_iter: int | None):
        """The elastic nlpsol (one per iteration budget, built on first use)."""
        if max_iter not in self._nlpsols:
            user = {**self._user, **({"max_iter": int(max_iter)} if max_iter is not None else {})}
            opts = BACKENDS["ipopt"]().options(self._defaults, user, self._wall, None, None)
            opts["ipopt"].update(ELASTIC_IPOPT)
            name = "gtl_elastic" + (f"_it{max_iter}" if max_iter is not None else "")
            self._nlpsols[max_iter] = ca.nlpsol(name, "ipopt", self._nlp, {**opts, **self._derivs, "calc_lam_p": False})
        return self._nlpsols[max_iter]


def elastic_problem(solver) -> ElasticProblem:
    """The solver's elastic problem, built on first use and kept as long as the solver lives."""
    ep = _CACHE.get(solver)
    if ep is None:
        ep = _CACHE[solver] = ElasticProblem(solver)
    return ep


def group_names(solver) -> list[str]:
    """The constraint groups in row order of first appearance: what `ms_violation_group` indexes."""
    return elastic_problem(solver).group_names


def solve_elastic(solver, tau, w0=None, start: str = "cold", max_iter: int | None = None) -> ElasticResult:
    """The least scaled constraint violation of task tau reachable from w0 (default: the cold guess)."""
    return elastic_problem(solver).solve(tau, w0, start, max_iter)


def least_infeasible(solver, tau, results) -> tuple[np.ndarray | None, int]:
    """(w, index) of the result whose final iterate violates the constraints least (scaled inf-norm);
    (None, -1) where none has an iterate."""
    ep = elastic_problem(solver)
    best, best_v, best_i = None, math.inf, -1
    for i, r in enumerate(results):
        w = getattr(r, "w", None)
        if w is None:
            continue
        v = ep.violation(w, tau)
        if v < best_v:
            best, best_v, best_i = np.asarray(w, float), v, i
    return best, best_i
