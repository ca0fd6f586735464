"""Solver backends: which CasADi NLP solver runs a problem's NLP, with its options and start policy.

Like rockit, the problem (problems/base.py), its transcription (problems/schemes.py, a problem's
transcribe) and the solver are apart: a backend is one class here and one line in BACKENDS.
`problem.solver` in a config picks one:

    solver:
      backend: ipopt          # ipopt | sqpmethod | fatrop
      codegen: auto           # auto: compile per-block C when the problem has blocks and gcc is there
                              # (one warning line and the SX interpreter otherwise) | on | off
      codegen_flags: [-O1]
      options: {tol: 1.0e-6}  # the backend's own options, over the problem's defaults for it

This module imports no CasADi at module level: configs are checked without it.
"""
from __future__ import annotations

import math
from typing import ClassVar

from gtl_pipeline.checks import ConfigError, check

SOLVER_KEYS = ("backend", "codegen", "codegen_flags", "options", "warm_mu_init", "guided_max_iter", "drop_hessian")
# guided_max_iter None: the problem's own budget (Problem.guided_max_iter); 0: no budget of its own
SOLVER_DEFAULTS = {"backend": "ipopt", "codegen": "auto", "codegen_flags": ["-O1"], "options": {}, "warm_mu_init": None,
                   "guided_max_iter": None, "drop_hessian": []}
# drop_hessian: block kinds whose rows' curvature the compiled NLP leaves out of hess_lag (an inexact
# Newton matrix, the Jacobian exact; blocks.BlockNLP.compiled); measured slower on walking (README)
CODEGEN_MODES = ("auto", "on", "off")


def parse_solver_section(value) -> dict:
    """The `problem.solver` mapping, checked (every error names its field), over SOLVER_DEFAULTS."""
    if value is None:
        return {**SOLVER_DEFAULTS, "options": {}}
    check(isinstance(value, dict), "problem.solver", f"must be a mapping, got {type(value).__name__}")
    unknown = sorted(set(value) - set(SOLVER_KEYS))
    if unknown:
        raise ConfigError(f"problem.solver.{unknown[0]}: unknown key (allowed: {', '.join(SOLVER_KEYS)})")
    out = {**SOLVER_DEFAULTS, **value}
    check(out["backend"] in BACKENDS, "problem.solver.backend",
          f"must be one of {', '.join(BACKENDS)}, got {out['backend']!r}")
    check(out["codegen"] in CODEGEN_MODES, "problem.solver.codegen",
          f"must be one of {', '.join(CODEGEN_MODES)}, got {out['codegen']!r}")
    flags = out["codegen_flags"]
    check(isinstance(flags, (list, tuple)) and all(isinstance(f, str) and f.startswith("-") for f in flags),
          "problem.solver.codegen_flags", "must be a list of compiler flags such as -O1")
    check(isinstance(out["options"], dict), "problem.solver.options", "must be a mapping of the backend's options")
    mu = out["warm_mu_init"]
    if mu is not None:
        check(isinstance(mu, (int, float)) and not isinstance(mu, bool) and math.isfinite(mu) and 0 < mu < 1,
              "problem.solver.warm_mu_init", f"must be a number in (0, 1), got {mu!r}")
    budget = out["guided_max_iter"]
    if budget is not None:
        check(isinstance(budget, int) and not isinstance(budget, bool) and budget >= 0, "problem.solver.guided_max_iter",
              f"must be an integer >= 0 (0: no budget of its own), got {budget!r}")
    drop = out["drop_hessian"]
    check(isinstance(drop, (list, tuple)) and all(isinstance(k, str) for k in drop), "problem.solver.drop_hessian",
          "must be a list of block kind names such as walk_interior_dynamics")
    out["codegen_flags"] = list(flags)
    out["drop_hessian"] = list(drop)
    return out


class Backend:
    """A CasADi nlpsol plugin with its options and its start policy."""

    name: ClassVar[str]
    plugin: ClassVar[str]
    # Whether the plugin takes user derivative functions (grad_f, jac_g, hess_lag): the compiled
    # per-block evaluation needs them. Only CasADi's Ipopt interface does.
    takes_derivatives: ClassVar[bool] = False
    # Whether the plugin needs the NLP in stage order (x_k+1 = F(x_k, u_k), rows per stage): the solver
    # then solves the problem's stage form (Problem.stage_form) and maps w to it and back.
    needs_stages: ClassVar[bool] = False

    def options(self, defaults: dict, user: dict, wall_limit_s: float | None, warm: str | None,
                warm_mu_init: float | None, equality=None) -> dict:
        """nlpsol options. warm: None (cold), 'primal' (a guess), 'primal_dual' (an iterate);
        equality: which constraint rows are equalities (lbg == ubg)."""
        raise NotImplementedError

    def status(self, stats: dict) -> tuple[str, str, int]:
        """(status, outcome 'solved' | 'acceptable' | 'failed', iterations) from solver.stats()."""
        status = str(stats.get("return_status", "unknown"))
        ok = bool(stats.get("success", False))
        return status, "solved" if ok else "failed", int(stats.get("iter_count", -1))

    # the start ladder: what a shard's task starts from, and what follows a failure
    def solve_task(self, solver, tau, guided: dict, warm_from_targets: bool = True, iterate=None):
        """A stored primal-dual iterate first (full GTL re-solving its fixed tasks), then the targets
        Z as a primal guess (GTL-0, guided), then the cold guess; every failed attempt's time is
        added to the result that is kept, and the start that produced it is recorded."""
        first = None
        # a guided task's attempts have the guided budget (ProblemSolver.guided_max_iter); an
        # original solve keeps the backend's max_iter, which its infeasibility verdict needs
        budget = {"max_iter": solver.guided_max_iter} if guided and solver.guided_max_iter else {}
        if iterate is not None:
            first = solver.solve(tau, warm=iterate, warm_duals=True, start="warm_iterate", **guided, **budget)
            if first.success:
                return first
        if guided and warm_from_targets:
            x0 = solver.problem.guess_from_trajectory(tau, guided["Z_X"], guided["Z_T"])
            res = _add_cost(solver.solve(tau, x0=x0, start="warm", **guided, **budget), first)
            if res.success:
                return res
            return _add_cost(solver.solve(tau, start="cold_fallback", **guided, **budget), res)
        return _add_cost(solver.solve(tau, start="cold_fallback" if first is not None else None, **guided, **budget),
                         first)


def _add_cost(res, failed):
    if failed is not None:  # the failed attempt was paid for too
        res.solve_time_s += failed.solve_time_s
        res.wall_time_s += failed.wall_time_s
    return res


class Ipopt(Backend):
    name = plugin = "ipopt"
    takes_derivatives = True

    def options(self, defaults, user, wall_limit_s, warm, warm_mu_init, equality=None):
        ip = {"print_level": 0, "sb": "yes", **defaults, **user}
        if wall_limit_s:
            ip["max_wall_time"] = float(wall_limit_s)
        if warm == "primal_dual":
            # Adaptive mu from a primal-dual iterate (the iterate's mu is small: a monotone restart
            # from mu_init would first walk away from it)
            ip.update({"warm_start_init_point": "yes", "mu_init": 1e-4, "warm_start_bound_push": 1e-6,
                       "warm_start_mult_bound_push": 1e-6, "warm_start_slack_bound_push": 1e-6,
                       "mu_strategy": "adaptive"})
        elif warm == "primal" and warm_mu_init is not None:
            ip.update({"mu_init": float(warm_mu_init), "warm_start_init_point": "yes",
                       "warm_start_bound_push": 1e-6, "warm_start_slack_bound_push": 1e-6})
        return {"ipopt": ip, "print_time": False, "error_on_fail": False}

    def status(self, stats):
        status = str(stats.get("return_status", "unknown"))
        outcome = {"Solve_Succeeded": "solved", "Solved_To_Acceptable_Level": "acceptable"}.get(status, "failed")
        return status, outcome, int(stats.get("iter_count", -1))


class SQPMethod(Backend):
    """CasADi's sqpmethod with a sparse QP solver (default osqp); exact Hessian."""

    name = plugin = "sqpmethod"

    def options(self, defaults, user, wall_limit_s, warm, warm_mu_init, equality=None):
        opts = {"qpsol": "osqp", "print_header": False, "print_iteration": False, "print_status": False,
                "print_time": False, "error_on_fail": False, "max_iter": 100, "tol_pr": 1e-6, "tol_du": 1e-6,
                "convexify_strategy": "regularize"}
        opts.update(defaults)
        opts.update(user)
        qp = {"error_on_fail": False}
        if opts["qpsol"] == "osqp":
            qp["osqp"] = {"verbose": False, "max_iter": 4000, "eps_abs": 1e-8, "eps_rel": 1e-8, "polish": True}
        elif opts["qpsol"] == "qrqp":
            qp.update(print_iter=False, print_header=False, print_info=False)
        opts["qpsol_options"] = {**qp, **opts.get("qpsol_options", {})}
        return opts  # sqpmethod has no time limit option: max_iter bounds it


class Fatrop(Backend):
    """fatrop (structure-exploiting interior point for optimal control) through CasADi. It needs the
    NLP in stage order: the solver asks the problem for its stage form (Problem.stage_form) and gives
    fatrop the structure and the compiled derivatives (`structure_detection: auto` where a problem
    has none, which finds the stages of a plain OCP only). fatrop has no time limit option, and no
    warm-start switch of Ipopt's kind: a primal-dual start only lowers its initial barrier."""

    name = plugin = "fatrop"
    needs_stages = True

    def options(self, defaults, user, wall_limit_s, warm, warm_mu_init, equality=None):
        fo = {"print_level": 0, **defaults, **user}
        opts = {"structure_detection": "auto", "print_time": False, "error_on_fail": False, "fatrop": fo,
                "equality": [bool(e) for e in equality] if equality is not None else []}
        if warm == "primal_dual":
            fo.setdefault("mu_init", 1e-4)
        elif warm == "primal" and warm_mu_init is not None:
            fo.setdefault("mu_init", float(warm_mu_init))
        return opts

    # fatrop's IpSolverReturnFlag, in Ipopt's words where they mean the same
    FLAGS = {0: ("Solve_Succeeded", "solved"), 1: ("Maximum_Iterations_Exceeded", "failed"),
             2: ("Solved_To_Acceptable_Level", "acceptable"), 3: ("Infeasible_Problem_Detected", "failed"),
             4: ("Line_Search_Failed", "failed"), 5: ("Error_In_Step_Computation", "failed")}

    def status(self, stats):
        iters = int(stats.get("iter_count", -1))
        flag = (stats.get("fatrop") or {}).get("return_flag")
        if flag in self.FLAGS:
            return (*self.FLAGS[flag], iters)
        return f"fatrop_return_flag_{flag}", "solved" if stats.get("success", False) else "failed", iters


BACKENDS: dict[str, type[Backend]] = {c.name: c for c in (Ipopt, SQPMethod, Fatrop)}


def get_backend(name: str) -> Backend:
    if name not in BACKENDS:
        raise ConfigError(f"problem.solver.backend: unknown backend {name!r} (known: {', '.join(BACKENDS)})")
    return BACKENDS[name]()
