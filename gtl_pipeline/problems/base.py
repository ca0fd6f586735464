"""The problem interface: an immutable description, a symbolic transcription, a solver built once.

Like crocoddyl (model vs data) and rockit (parametric problem re-solved with new values), a
`Problem` is cheap and picklable; `Problem.build()` makes a `ProblemSolver` that owns the CasADi
`nlpsol`. The task tau, the GTL targets Z, the multipliers lambda, rho and gamma are NLP
*parameters*, so a worker builds the NLP once and re-solves it for every task of its shards.

The guided objective is written on the L_T-sample representation the network outputs:

    J / J0  +  rho / 2 * D,
    D = mean_t sum_c ((X_tc - Z_tc + lam_tc) / s_c)^2  +  ((gamma (T - Z_T) + lam_T) / s_T)^2

with s the problem's per-channel scales and J0 its nominal cost, so rho means the same thing for
every problem: rho * D / (J / J0) is how hard the guidance pulls relative to optimality.
"""
from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Callable, ClassVar

import casadi as ca
import numpy as np

from gtl_pipeline.config import ConfigError, check

def outcome_of(status: str) -> str:
    if status == "Solve_Succeeded":
        return "solved"
    if status == "Solved_To_Acceptable_Level":
        return "acceptable"
    return "failed"


def merge_options(problem_name: str, defaults: dict, config: dict | None) -> dict:
    """The config's `problem:` section over the problem's defaults; an unknown key names the field."""
    config = dict(config or {})
    unknown = sorted(set(config) - set(defaults))
    if unknown:
        raise ConfigError(f"problem.{unknown[0]}: unknown key for {problem_name} (allowed: {', '.join(defaults)})")
    return {**defaults, **config}


@dataclass(frozen=True)
class TaskParameter:
    name: str
    low: float
    high: float
    unit: str = ""
    doc: str = ""


@dataclass(frozen=True)
class TaskSpace:
    """Named task parameters with ranges; uniform sampling with an explicit seed."""

    params: tuple[TaskParameter, ...]

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.params]

    @property
    def units(self) -> list[str]:
        return [p.unit for p in self.params]

    @property
    def m(self) -> int:
        return len(self.params)

    @property
    def low(self) -> np.ndarray:
        return np.array([p.low for p in self.params], dtype=float)

    @property
    def high(self) -> np.ndarray:
        return np.array([p.high for p in self.params], dtype=float)

    def sample(self, n: int, seed: int) -> np.ndarray:
        rng = np.random.default_rng(seed)
        return self.low + (self.high - self.low) * rng.random((n, self.m))

    def as_dict(self, tau) -> dict[str, float]:
        return {name: float(v) for name, v in zip(self.names, np.asarray(tau).ravel())}

    @classmethod
    def from_config(cls, defaults: dict[str, TaskParameter], ranges: dict | None, section: str) -> "TaskSpace":
        """Override the default ranges of the named parameters; unknown names and low > high are errors."""
        ranges = ranges or {}
        check(isinstance(ranges, dict), section, "must be a mapping name -> [low, high]")
        unknown = sorted(set(ranges) - set(defaults))
        if unknown:
            raise ConfigError(f"{section}.{unknown[0]}: unknown task parameter (known: {', '.join(defaults)})")
        params = []
        for name, default in defaults.items():
            if name in ranges:
                rng = ranges[name]
                fld = f"{section}.{name}"
                check(isinstance(rng, (list, tuple)) and len(rng) == 2, fld, f"must be a [low, high] pair, got {rng!r}")
                lo, hi = (float(v) for v in rng)
                check(math.isfinite(lo) and math.isfinite(hi), fld, "bounds must be finite")
                check(lo <= hi, fld, f"low ({lo}) > high ({hi})")
                check(default.low <= lo and hi <= default.high, fld,
                      f"[{lo}, {hi}] is outside the supported range [{default.low}, {default.high}]")
                params.append(TaskParameter(name, lo, hi, default.unit, default.doc))
            else:
                params.append(default)
        return cls(tuple(params))


@dataclass
class Transcription:
    """The symbolic NLP of one problem, built once. All SX; numeric bounds may depend on tau."""

    w: ca.SX
    g: ca.SX
    J: ca.SX
    tau: ca.SX
    X_samples: ca.SX  # [L_T, p], a function of w consistent with the collocation scheme
    T: ca.SX
    U_samples: ca.SX  # [L_T, q]
    bounds: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]
    extras: dict[str, ca.SX] = field(default_factory=dict)  # name -> [L_T, k]


@dataclass
class SolveResult:
    """One solve, numpy only: small enough to send back from a worker process."""

    X: np.ndarray
    T: float
    U: np.ndarray
    status: str
    outcome: str
    iterations: int
    solve_time_s: float  # CPU seconds of the solving process
    wall_time_s: float
    cost: float  # J, un-normalised
    guide_distance: float  # D (NaN when unguided)
    start: str = "cold"
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    w: np.ndarray | None = None
    lam_g: np.ndarray | None = None
    lam_x: np.ndarray | None = None

    @property
    def success(self) -> bool:
        return self.outcome != "failed"


class Problem(ABC):
    """A trajectory optimisation problem family, parametrised by the task tau."""

    name: ClassVar[str]
    state_names: list[str]
    control_names: list[str]
    L_T: int
    task_space: TaskSpace
    error_channels: list[int]
    channel_scales: np.ndarray
    T_scale: float
    cost_scale: float
    extra_names: dict[str, list[str]] = {}  # extras of the transcription -> column names (stored in shards)

    @abstractmethod
    def transcribe(self) -> Transcription: ...

    @abstractmethod
    def initial_guess(self, tau: np.ndarray) -> np.ndarray: ...

    @abstractmethod
    def guess_from_trajectory(self, tau: np.ndarray, X: np.ndarray, T: float) -> np.ndarray: ...

    def ipopt_options(self) -> dict:
        return {"max_iter": 1000, "tol": 1e-8, "acceptable_tol": 1e-5, "acceptable_iter": 10}

    @property
    def p(self) -> int:
        return len(self.state_names)

    @property
    def q(self) -> int:
        return len(self.control_names)

    @property
    def position_names(self) -> list[str]:
        """Generalised positions (the rest of the state is their velocities, in the same order)."""
        return self.state_names[: self.p // 2]

    def build(self) -> "ProblemSolver":
        return ProblemSolver(self)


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
        inv_s = ca.DM(1.0 / np.asarray(problem.channel_scales, dtype=float)).T  # row [1, p]
        dev = (tr.X_samples - Z_X + lam_X) * ca.repmat(inv_s, L_T, 1)
        D = ca.sumsqr(dev) / L_T + ((gamma * (tr.T - Z_T) + lam_T) / problem.T_scale) ** 2
        J_norm = tr.J / problem.cost_scale
        self.P = ca.vertcat(tr.tau, ca.vec(Z_X), Z_T, ca.vec(lam_X), lam_T, rho, gamma)
        nlp = {"x": tr.w, "p": self.P, "f": J_norm + rho / 2 * D, "g": tr.g}
        self._nlp = nlp
        self._base_opts = {"ipopt": {"print_level": 0, "sb": "yes", **problem.ipopt_options()},
                           "print_time": False, "error_on_fail": False}
        self._cold = ca.nlpsol("gtl_cold", "ipopt", nlp, self._base_opts)
        self._warm = None  # built lazily: only dual warm starts need it
        extra_names = list(tr.extras)
        self._extra_names = extra_names
        self._outputs = ca.Function(
            "outputs", [tr.w, self.P],
            [tr.X_samples, tr.T, tr.U_samples, tr.J, D, *[tr.extras[k] for k in extra_names]],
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
              x0: np.ndarray | None = None, warm: SolveResult | None = None, warm_duals: bool = False,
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
        extras = {k: np.asarray(v) for k, v in zip(self._extra_names, outs[5:])}
        guided = Z_X is not None
        return SolveResult(
            X=X, T=T.item(), U=U, status=status, outcome=outcome_of(status), iterations=iters,
            solve_time_s=cpu, wall_time_s=wall, cost=J.item(), guide_distance=D.item() if guided else math.nan,
            start=start, extras=extras, w=w, lam_g=np.asarray(sol["lam_g"]).ravel(),
            lam_x=np.asarray(sol["lam_x"]).ravel(),
        )

    def _failed(self, status, start, cpu, wall) -> SolveResult:
        pb = self.problem
        nan = np.full((pb.L_T, pb.p), np.nan)
        extras = {k: np.full(v.shape, np.nan) for k, v in self.tr.extras.items()}
        return SolveResult(X=nan, T=math.nan, U=np.full((pb.L_T, pb.q), np.nan), status=status, outcome="failed",
                           iterations=-1, solve_time_s=cpu, wall_time_s=wall, cost=math.nan,
                           guide_distance=math.nan, start=start, extras=extras)
