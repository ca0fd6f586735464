"""The solver of a problem: its NLP built once per process, re-solved for every task.

Composes the three parts (see problems/base.py, problems/schemes.py, problems/backends.py): the
problem's transcription (one SX graph, or blocks that can be compiled), the backend (Ipopt,
sqpmethod, fatrop) with its options, and the evaluation mode (`codegen`).

Two NLPs share the transcription: the original one (parameters tau) and the guided one, whose
objective adds the guidance term and whose parameters are (tau, Z, lam, rho, gamma):

    J / J0 + rho / 2 * D,
    D = (1/L_T) sum_t sum_c (w_c (X_tc - Z_tc + lam_tc))^2 + (w_T (gamma (T - Z_T) + lam_T))^2,

``(w, w_T) = problem.channel_weights()`` (1 / channel_scales, 1 / T_scale), the weights of the
training loss too (training.py, loss 'problem'): with lam = 0, D of a solution X against a
prediction Z is the loss of Z against X, so the ADMM penalty and the network's fit measure the same
thing. rho * D / (J / J0) (logged per iteration) is how hard the guidance pulls against optimality.
Each NLP and each start kind (cold, primal guess, primal-dual iterate) gets its own nlpsol, built on
first use.
"""
from __future__ import annotations

import math
import os
import time
from typing import TYPE_CHECKING, NamedTuple

import casadi as ca
import numpy as np

from gtl_pipeline.checks import ConfigError
from gtl_pipeline.problems.backends import get_backend
from gtl_pipeline.problems.blocks import CompileUnavailable, warn
from gtl_pipeline.problems.process_memory import keep_freed_memory
from gtl_pipeline.problems.results import SolveResult

if TYPE_CHECKING:  # annotations only: base.py builds this solver (Problem.build), it is not imported back
    from gtl_pipeline.problems.base import Problem


def codegen_flags(spec: dict) -> tuple[str, ...]:
    """problem.solver.codegen_flags, or $GTL_CODEGEN_FLAGS (space-separated) where set: the test
    suite compiles with -O0, in about a third of -O1's time."""
    env = os.environ.get("GTL_CODEGEN_FLAGS")
    return tuple(env.split()) if env else tuple(spec["codegen_flags"])


class Iterate(NamedTuple):
    """A primal-dual point of the NLP (what `solve(warm=...)` starts from; a SolveResult has them too)."""

    w: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray


class ProblemSolver:
    """Owns the nlpsol instances of one problem; `solve` re-solves them for a new task.

    Not thread-safe (Ipopt + MUMPS): one per process.
    """

    def __init__(self, problem: Problem, spec: dict | None = None, log=None):
        t0 = time.perf_counter()
        keep_freed_memory()  # MUMPS' per-iteration workspace stays in the heap (process_memory.py)
        self.problem = problem
        self.spec = spec if spec is not None else problem.solver_spec()
        self.backend = get_backend(self.spec["backend"])
        tr = problem.transcribe()
        self.tr = tr
        L_T, p = problem.L_T, problem.p
        self.n_w = tr.w.numel()
        self.n_g = tr.blocks.n_g if tr.blocks is not None else tr.g.numel()  # tr.g may be lazy (not built)
        Z_X = ca.SX.sym("Z_X", L_T, p)
        lam_X = ca.SX.sym("lam_X", L_T, p)
        Z_T, lam_T, rho, gamma = (ca.SX.sym(n) for n in ("Z_T", "lam_T", "rho", "gamma"))
        w_X, w_T = problem.channel_weights()  # the training loss's weights too (one norm)

        def distance(X, T):
            dev = (X - Z_X + lam_X) * ca.repmat(ca.DM(w_X).T, L_T, 1)  # row [1, p] per sample
            return ca.sumsqr(dev) / L_T + (w_T * (gamma * (T - Z_T) + lam_T)) ** 2

        D = distance(tr.X_samples, tr.T)
        self._guide = ca.vertcat(ca.vec(Z_X), Z_T, ca.vec(lam_X), lam_T, rho, gamma)
        self.P = ca.vertcat(tr.tau, self._guide)
        self._penalty = rho / 2 * D
        # A backend that needs stage order (fatrop) solves the problem's stage form over y; w = y[...]
        self.stage = None
        if self.backend.needs_stages:
            self.stage = problem.stage_form(tr)
            if self.stage is None:
                raise ConfigError(f"problem.solver.backend: {self.backend.name} needs the NLP in stage order, and "
                                  f"{problem.name} (with these options) has no stage form")
            self._y = ca.SX.sym("y", self.stage.n_y)
            T_y = ca.substitute(tr.T, tr.w, self.stage.w_of(self._y))  # the guided samples from one stage each
            self._penalty_y = rho / 2 * distance(self.stage.samples(self._y, tr.tau), T_y)
        self.mode = self._choose_mode(log)
        if self.mode != "compiled" and self.spec["drop_hessian"]:
            warn(f"{self.problem.name}: problem.solver.drop_hessian applies to the compiled NLP only: the exact "
                 "Hessian is used")
        self._solvers: dict[tuple[bool, str | None], ca.Function] = {}
        self._outputs = self._make_outputs(D)
        self._solver(guided=False, warm=None)  # the original NLP now: what a build time should count
        self.build_time_s = time.perf_counter() - t0

    def _make_outputs(self, D) -> ca.Function:
        """(w, P) -> X, T, U, J, D, extras..., scalars...: evaluated once after each solve.

        From the transcription's `outputs` Function where it has one (the walking problem: its samples'
        inverse dynamics as one per-sample Function mapped over the samples, never expanded into SX),
        else one SX Function of the transcription's fields."""
        tr, problem = self.tr, self.problem
        scalar_names = list(problem.scalar_names)
        if tr.outputs is None:
            self._extra_names = list(tr.extras)
            self._extra_shapes = {k: v.shape for k, v in tr.extras.items()}
            scalars = list(tr.scalars)
        else:
            names = tr.outputs.name_out()
            if names[:4] != ["X_samples", "T", "U_samples", "J"] or tr.outputs.name_in() != ["w", "tau"]:
                raise ValueError(f"{problem.name}: transcription outputs must map (w, tau) -> X_samples, T, U_samples, "
                                 f"J, extra_*, scalar_*; got {tr.outputs.name_in()} -> {names}")
            ex = [n for n in names[4:] if n.startswith("extra_")]
            scalars = [n[len("scalar_"):] for n in names[4:] if n.startswith("scalar_")]
            if len(ex) + len(scalars) != len(names) - 4:
                raise ValueError(f"{problem.name}: transcription outputs {names[4:]}: extra_* or scalar_* only")
            self._extra_names = [n[len("extra_"):] for n in ex]
            self._extra_shapes = {n[len("extra_"):]: tr.outputs.size_out(n) for n in ex}
        self._scalar_names = scalar_names
        if set(scalars) != set(scalar_names):
            raise ValueError(f"{problem.name}: transcription scalars {sorted(scalars)} != scalar_names {scalar_names}")
        if tr.outputs is None:
            return ca.Function(
                "outputs", [tr.w, self.P],
                [tr.X_samples, tr.T, tr.U_samples, tr.J, D, *[tr.extras[k] for k in self._extra_names],
                 *[tr.scalars[k] for k in self._scalar_names]],
            )
        w, P = ca.MX.sym("w", self.n_w), ca.MX.sym("P", self.P.numel())
        base = tr.outputs.call({"w": w, "tau": P[:tr.tau.numel()]})
        D_mx = ca.Function("guide_distance", [tr.w, self.P], [D])(w, P)
        return ca.Function(
            "outputs", [w, P],
            [base["X_samples"], base["T"], base["U_samples"], base["J"], D_mx,
             *[base[f"extra_{k}"] for k in self._extra_names], *[base[f"scalar_{k}"] for k in self._scalar_names]],
        )

    def _choose_mode(self, log) -> str:
        """'compiled' when the transcription has blocks and codegen is not off (and gcc exists), else 'sx'."""
        want = self.spec["codegen"]
        blocks = self.stage.nlp if self.stage is not None else self.tr.blocks
        # the stage form's compiled derivatives reach fatrop through its function cache (stages.py)
        takes = self.backend.takes_derivatives or self.stage is not None
        if want == "off" or blocks is None or not takes:
            if want == "on":
                why = "this problem has no blocks" if blocks is None else \
                    f"backend {self.backend.name} takes no user derivative functions"
                warn(f"{self.problem.name}: problem.solver.codegen: on, but {why}; using the SX interpreter")
            return "sx"
        try:
            blocks.library(flags=codegen_flags(self.spec), log=log)
            return "compiled"
        except CompileUnavailable as exc:
            if want == "on":
                raise
            warn(f"{exc}: solving {self.problem.name} with the SX interpreter (slower)")
            return "sx"

    def _nlp(self, guided: bool) -> tuple[dict, dict]:
        tr, pb = self.tr, self.problem
        if self.stage is not None:
            extra = (self._y, self._guide, self._penalty_y) if guided else None
            opts = {**self.stage.structure_options(), "calc_lam_p": False}
            if self.mode == "compiled":
                c = self.stage.oracle(extra=extra, drop_hessian=tuple(self.spec["drop_hessian"]))
                return c["nlp"], {**opts, "cache": c["cache"]}
            f, g = self.stage.nlp.sx(self._y)
            return {"x": self._y, "p": self.P if guided else tr.tau, "f": f + (self._penalty_y if guided else 0),
                    "g": g}, opts
        if self.mode == "compiled":
            c = tr.blocks.compiled(extra=(tr.w, self._guide, self._penalty) if guided else None,
                                   drop_hessian=tuple(self.spec["drop_hessian"]))
            return c["nlp"], {**c["options"], "calc_lam_p": False}
        f = tr.J / pb.cost_scale + (self._penalty if guided else 0)
        return {"x": tr.w, "p": self.P if guided else tr.tau, "f": f, "g": tr.g}, {}

    def _solver(self, guided: bool, warm: str | None, max_iter: int | None = None) -> ca.Function:
        key = (guided, warm, max_iter)
        if key not in self._solvers:
            nlp, extra = self._nlp(guided)
            pb, spec = self.problem, self.spec
            user = {**spec["options"], **({"max_iter": int(max_iter)} if max_iter is not None else {})}
            opts = self.backend.options(pb.solver_defaults.get(self.backend.name, {}), user,
                                        (getattr(pb, "opts", None) or {}).get("solve_time_limit_s"),
                                        warm, spec.get("warm_mu_init"), equality=self._equality())
            name = f"gtl_{'guided' if guided else 'original'}_{warm or 'cold'}" + (f"_it{max_iter}" if max_iter else "")
            self._solvers[key] = ca.nlpsol(name, self.backend.plugin, nlp, {**opts, **extra})
        return self._solvers[key]

    def _equality(self) -> list[bool]:
        """Rows with lbg == ubg, at the centre of the task space (the problems' lbg/ubg do not depend on tau)."""
        ts = self.problem.task_space
        centre = 0.5 * (ts.low + ts.high)
        _, _, lbg, ubg = self.tr.bounds(centre) if self.stage is None else self.stage.bounds(centre)
        return list(np.asarray(lbg) == np.asarray(ubg))

    @property
    def size(self) -> dict:
        out = {"variables": int(self.n_w), "constraints": int(self.n_g), "parameters": int(self.P.numel()),
               "mode": self.mode, "backend": self.backend.name}
        if self.stage is not None:
            out.update(stage_variables=int(self.stage.n_y), stage_constraints=int(self.stage.nlp.n_g),
                       stages=len(self.stage.nx))
        return out

    def parameters(self, tau, Z_X=None, Z_T=None, lam_X=None, lam_T=None, rho=0.0, gamma=1.0) -> np.ndarray:
        """The guided NLP's parameter vector (tau, Z, lam, rho, gamma); zeros where unguided."""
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

    @property
    def guided_max_iter(self) -> int | None:
        """The iteration budget of every attempt of a guided task and of a solve from a prediction
        (`problem.solver.guided_max_iter`, else the problem's own; None: the backend's max_iter)."""
        value = self.spec.get("guided_max_iter")
        if value is None:
            value = getattr(self.problem, "guided_max_iter", None)
        return int(value) if value else None

    def solve_task(self, tau, Z_X=None, Z_T=None, lam_X=None, lam_T=None, rho=0.0, gamma=1.0,
                   warm_from_targets: bool = True, iterate: Iterate | None = None) -> SolveResult:
        """One task with the backend's start ladder (stored iterate, targets, cold) and fallbacks."""
        guided = Z_X is not None and rho > 0
        kw = dict(Z_X=Z_X, Z_T=Z_T, lam_X=lam_X, lam_T=lam_T, rho=rho, gamma=gamma) if guided else {}
        return self.backend.solve_task(self, tau, kw, warm_from_targets, iterate)

    def solve(self, tau, Z_X=None, Z_T=None, lam_X=None, lam_T=None, rho=0.0, gamma=1.0,
              x0: np.ndarray | None = None, warm: SolveResult | Iterate | None = None, warm_duals: bool = False,
              start: str | None = None, max_iter: int | None = None,
              bounds: tuple | None = None) -> SolveResult:
        """Solve one task. x0 overrides the cold guess; `warm` + `warm_duals` reuses primal and dual values.

        The original NLP unless rho > 0 with targets (the guided one). `max_iter`: a bounded budget
        (a repair of a prediction: a few iterations of the original NLP from it); the result is what
        the solver holds when the budget runs out (status Maximum_Iterations_Exceeded, outcome
        'failed'), so its X can still be validated. `bounds`: (lbw, ubw, lbg, ubg) instead of the
        transcription's for this task (the same NLP with some variables fixed or some rows released:
        a walking transition step between two periodic steps, simulation/walk_plan.py)."""
        tau = np.asarray(tau, float).ravel()
        guided = Z_X is not None and rho > 0
        pvec = self.parameters(tau, Z_X, Z_T, lam_X, lam_T, rho, gamma)
        lbw, ubw, lbg, ubg = self.tr.bounds(tau) if bounds is None else bounds
        args = {"p": pvec if guided else tau, "lbx": lbw, "ubx": ubw, "lbg": lbg, "ubg": ubg}
        kind = None
        if warm is not None and warm.w is not None:
            args["x0"] = warm.w
            if warm_duals and warm.lam_g is not None:
                kind = "primal_dual"
                args["lam_g0"], args["lam_x0"] = warm.lam_g, warm.lam_x
            else:
                kind = "primal"
            start = start or "warm"
        elif x0 is not None:
            args["x0"] = x0
            kind = "primal"
            start = start or "warm"
        else:
            args["x0"] = self.problem.initial_guess(tau)
            start = start or "cold"
        solver = self._solver(guided, kind if kind == "primal_dual" or self.spec.get("warm_mu_init") else None,
                              max_iter)
        if self.stage is not None:  # the same solve on the stage form: y from w, w from y
            args = self._stage_args(args, tau)
        c0, t0 = time.process_time(), time.perf_counter()
        try:
            sol = solver(**args)
            status, outcome, iters = self.backend.status(solver.stats())
        except RuntimeError as exc:  # an evaluation error inside the solver: record it, never crash the shard
            return self._failed(f"Exception: {exc}".splitlines()[0][:200], start, time.process_time() - c0,
                                time.perf_counter() - t0)
        cpu, wall = time.process_time() - c0, time.perf_counter() - t0
        if self.stage is not None:
            lam_g, lam_x = self.stage.lam_from_stage(sol["lam_g"], sol["lam_x"], self.n_g)
            sol = {"x": self.stage.to_w(sol["x"]), "lam_g": lam_g, "lam_x": lam_x}
        w = np.asarray(sol["x"]).ravel()
        outs = self._outputs(w, pvec)
        X, T, U, J, D = (np.asarray(o) for o in outs[:5])
        n_ex = len(self._extra_names)
        extras = {k: np.asarray(v) for k, v in zip(self._extra_names, outs[5:5 + n_ex])}
        scalars = {k: float(np.asarray(v).item()) for k, v in zip(self._scalar_names, outs[5 + n_ex:])}
        return SolveResult(
            X=X, T=T.item(), U=U, status=status, outcome=outcome, iterations=iters,
            solve_time_s=cpu, wall_time_s=wall, cost=J.item(), guide_distance=D.item() if Z_X is not None else math.nan,
            start=start, extras=extras, scalars=scalars, w=w, lam_g=np.asarray(sol["lam_g"]).ravel(),
            lam_x=np.asarray(sol["lam_x"]).ravel(),
        )

    def _stage_args(self, args: dict, tau) -> dict:
        """nlpsol arguments on w (bounds, start, multipliers) as the stage form's."""
        st = self.stage
        out = dict(args)
        out["lbx"], out["ubx"], out["lbg"], out["ubg"] = st.bounds(tau, (args["lbx"], args["ubx"], args["lbg"], args["ubg"]))
        out["x0"] = st.lift(args["x0"], tau)
        if "lam_g0" in args:
            out["lam_g0"], out["lam_x0"] = st.lam_to_stage(args["lam_g0"], args["lam_x0"])
        return out

    def _failed(self, status, start, cpu, wall) -> SolveResult:
        pb = self.problem
        nan = np.full((pb.L_T, pb.p), np.nan)
        extras = {k: np.full(shape, np.nan) for k, shape in self._extra_shapes.items()}
        return SolveResult(X=nan, T=math.nan, U=np.full((pb.L_T, pb.q), np.nan), status=status, outcome="failed",
                           iterations=-1, solve_time_s=cpu, wall_time_s=wall, cost=math.nan,
                           guide_distance=math.nan, start=start, extras=extras,
                           scalars={k: math.nan for k in self._scalar_names})
