"""The solver of a problem: its CasADi NLP built once, re-solved for every task (see problems/base.py).

Guided objective: ``J / J0 + rho / 2 * D`` with

    D = (1/L_T) sum_t sum_c (w_c (X_tc - Z_tc + lam_tc))^2 + (w_T (gamma (T - Z_T) + lam_T))^2,

``(w, w_T) = problem.channel_weights()`` (1 / channel_scales, 1 / T_scale). These are the weights
of the training loss too (training.py, loss 'problem'): with lam = 0, D of a solution X against a
prediction Z is the loss of Z against X, so the ADMM penalty and the network's fit measure the same
thing. What rho means: rho * D is a fraction of the nominal cost J0; rho = 1 and a deviation of one
scale s_c in one channel over the whole trajectory add J0 / 2 to the objective, and
rho * D / (J / J0) (reported by `gtl iterate` as rho*D/J) is how hard the guidance pulls against
optimality.
"""
from __future__ import annotations

import math
import time
from typing import NamedTuple

import casadi as ca
import numpy as np

from gtl_pipeline.problems.base import Problem, SolveResult, outcome_of


class Iterate(NamedTuple):
    """A primal-dual point of the NLP (what `solve(warm=...)` starts from; a SolveResult has them too)."""

    w: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray


class ProblemSolver:
    """Owns the compiled nlpsol of one problem; `solve` re-solves it for a new task.

    Not thread-safe (Ipopt + MUMPS): one per process.
    """

    def __init__(self, problem: Problem):
        t0 = time.perf_counter()
        self.problem = problem
        tr = problem.transcribe()
        self.tr = tr
        L_T, p = problem.L_T, problem.p
        self.n_w = tr.w.numel()
        self.n_g = tr.g.numel()
        Z_X = ca.SX.sym("Z_X", L_T, p)
        lam_X = ca.SX.sym("lam_X", L_T, p)
        Z_T, lam_T, rho, gamma = (ca.SX.sym(n) for n in ("Z_T", "lam_T", "rho", "gamma"))
        w_X, w_T = problem.channel_weights()  # the training loss's weights too (one norm)
        dev = (tr.X_samples - Z_X + lam_X) * ca.repmat(ca.DM(w_X).T, L_T, 1)  # row [1, p] per sample
        D = ca.sumsqr(dev) / L_T + (w_T * (gamma * (tr.T - Z_T) + lam_T)) ** 2
        J_norm = tr.J / problem.cost_scale
        self.P = ca.vertcat(tr.tau, ca.vec(Z_X), Z_T, ca.vec(lam_X), lam_T, rho, gamma)
        nlp = {"x": tr.w, "p": self.P, "f": J_norm + rho / 2 * D, "g": tr.g}
        self._nlp = nlp
        ipopt = {"print_level": 0, "sb": "yes", **problem.ipopt_options(), **problem.solver_limits()}
        self._base_opts = {"ipopt": ipopt,
                           "print_time": False, "error_on_fail": False}
        self._cold = ca.nlpsol("gtl_cold", "ipopt", nlp, self._base_opts)
        self._warm = None  # built lazily: only dual warm starts need it
        extra_names = list(tr.extras)
        self._extra_names = extra_names
        self._scalar_names = list(problem.scalar_names)
        if set(tr.scalars) != set(self._scalar_names):
            raise ValueError(f"{problem.name}: transcription scalars {sorted(tr.scalars)} != scalar_names {self._scalar_names}")
        self._outputs = ca.Function(
            "outputs", [tr.w, self.P],
            [tr.X_samples, tr.T, tr.U_samples, tr.J, D, *[tr.extras[k] for k in extra_names],
             *[tr.scalars[k] for k in self._scalar_names]],
        )
        self.build_time_s = time.perf_counter() - t0

    @property
    def size(self) -> dict:
        return {"variables": int(self.n_w), "constraints": int(self.n_g), "parameters": int(self.P.numel())}

    def _warm_solver(self):
        if self._warm is None:
            opts = {**self._base_opts}
            # Adaptive mu from a primal-dual warm start: Talos walking warm median 0.25 CPU s vs 0.42 s
            # with the monotone strategy that cold starts prefer (benchmarks/bench_walk.py).
            opts["ipopt"] = {**opts["ipopt"], "warm_start_init_point": "yes", "mu_init": 1e-4,
                             "warm_start_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6,
                             "warm_start_slack_bound_push": 1e-6, "mu_strategy": "adaptive"}
            self._warm = ca.nlpsol("gtl_warm", "ipopt", self._nlp, opts)
        return self._warm

    def parameters(self, tau, Z_X=None, Z_T=None, lam_X=None, lam_T=None, rho=0.0, gamma=1.0) -> np.ndarray:
        pb = self.problem
        zeros = np.zeros((pb.L_T, pb.p))
        guided = Z_X is not None
        if rho > 0 and not guided:
            raise ValueError("rho > 0 needs targets Z_X and Z_T")
        parts = [
            np.asarray(tau, float).ravel(),
            np.asarray(Z_X if guided else zeros, float).ravel(order="F"),
            [float(Z_T) if guided else 0.0],
            np.asarray(lam_X if lam_X is not None else zeros, float).ravel(order="F"),
            [float(lam_T) if lam_T is not None else 0.0],
            [float(rho) if guided else 0.0],
            [float(gamma)],
        ]
        return np.concatenate([np.asarray(x, float).ravel() for x in parts])

    def solve(self, tau, Z_X=None, Z_T=None, lam_X=None, lam_T=None, rho=0.0, gamma=1.0,
              x0: np.ndarray | None = None, warm: SolveResult | Iterate | None = None, warm_duals: bool = False,
              start: str | None = None) -> SolveResult:
        """Solve one task. x0 overrides the cold guess; `warm` + `warm_duals` reuses primal and dual values."""
        tau = np.asarray(tau, float).ravel()
        pvec = self.parameters(tau, Z_X, Z_T, lam_X, lam_T, rho, gamma)
        lbw, ubw, lbg, ubg = self.tr.bounds(tau)
        args = {"p": pvec, "lbx": lbw, "ubx": ubw, "lbg": lbg, "ubg": ubg}
        solver = self._cold
        if warm is not None and warm.w is not None:
            args["x0"] = warm.w
            if warm_duals and warm.lam_g is not None:
                solver = self._warm_solver()
                args["lam_g0"], args["lam_x0"] = warm.lam_g, warm.lam_x
            start = start or "warm"
        elif x0 is not None:
            args["x0"] = x0
            start = start or "warm"
        else:
            args["x0"] = self.problem.initial_guess(tau)
            start = start or "cold"
        c0, t0 = time.process_time(), time.perf_counter()
        try:
            sol = solver(**args)
            stats = solver.stats()
            status = str(stats.get("return_status", "unknown"))
            iters = int(stats.get("iter_count", -1))
        except RuntimeError as exc:  # an evaluation error inside Ipopt: record it, never crash the shard
            return self._failed(f"Exception: {exc}".splitlines()[0][:200], start, time.process_time() - c0,
                                time.perf_counter() - t0)
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
        w = np.asarray(sol["x"]).ravel()
        outs = self._outputs(w, pvec)
        X, T, U, J, D = (np.asarray(o) for o in outs[:5])
        n_ex = len(self._extra_names)
        extras = {k: np.asarray(v) for k, v in zip(self._extra_names, outs[5:5 + n_ex])}
        scalars = {k: float(np.asarray(v).item()) for k, v in zip(self._scalar_names, outs[5 + n_ex:])}
        guided = Z_X is not None
        return SolveResult(
            X=X, T=T.item(), U=U, status=status, outcome=outcome_of(status), iterations=iters,
            solve_time_s=cpu, wall_time_s=wall, cost=J.item(), guide_distance=D.item() if guided else math.nan,
            start=start, extras=extras, scalars=scalars, w=w, lam_g=np.asarray(sol["lam_g"]).ravel(),
            lam_x=np.asarray(sol["lam_x"]).ravel(),
        )

    def _failed(self, status, start, cpu, wall) -> SolveResult:
        pb = self.problem
        nan = np.full((pb.L_T, pb.p), np.nan)
        extras = {k: np.full(v.shape, np.nan) for k, v in self.tr.extras.items()}
        return SolveResult(X=nan, T=math.nan, U=np.full((pb.L_T, pb.q), np.nan), status=status, outcome="failed",
                           iterations=-1, solve_time_s=cpu, wall_time_s=wall, cost=math.nan,
                           guide_distance=math.nan, start=start, extras=extras,
                           scalars={k: math.nan for k in self._scalar_names})
