"""The problem interface: an immutable description, a symbolic transcription, a solver built once.

Like crocoddyl (model vs data) and rockit (parametric problem re-solved with new values), a
`Problem` is cheap and picklable; `Problem.build()` makes a `ProblemSolver` (problems/solver.py)
that owns the CasADi `nlpsol`. This module imports no solver: parsing a config must stay cheap. The task tau, the GTL targets Z, the multipliers lambda, rho and gamma are NLP
*parameters*, so a worker builds the NLP once and re-solves it for every task of its shards.

The guided objective is written on the L_T-sample representation the network outputs:

    J / J0  +  rho / 2 * D,
    D = mean_t sum_c ((X_tc - Z_tc + lam_tc) / s_c)^2  +  ((gamma (T - Z_T) + lam_T) / s_T)^2

with s the problem's per-channel scales and J0 its nominal cost, so rho means the same thing for
every problem: rho * D / (J / J0) is how hard the guidance pulls relative to optimality.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Callable, ClassVar

import numpy as np

from gtl_pipeline.checks import ConfigError, check, check_float, is_number
from gtl_pipeline.problems.results import SolveResult  # noqa: F401 (part of the problem interface)

# Keys every problem section accepts, whatever the problem (merge_options adds them to its defaults).
# solve_time_limit_s: the backend's time limit for one solve (Ipopt's max_wall_time); a solve that runs
# out is recorded with its status (Maximum_WallTime_Exceeded), outcome 'failed', and so left out of
# training. None: no limit. solver: backend, codegen and backend options (problems/backends.py).
COMMON_OPTIONS = {"solve_time_limit_s": None, "solver": None}


def merge_options(problem_name: str, defaults: dict, config: dict | None) -> dict:
    """The config's `problem:` section over the problem's defaults; an unknown key names the field."""
    config = dict(config or {})
    defaults = {**COMMON_OPTIONS, **defaults}
    unknown = sorted(set(config) - set(defaults))
    if unknown:
        raise ConfigError(f"problem.{unknown[0]}: unknown key for {problem_name} (allowed: {', '.join(defaults)})")
    limit = config.get("solve_time_limit_s")
    if limit is not None:
        check_float("problem.solve_time_limit_s", limit, 0.0, low_open=True)
    from gtl_pipeline.problems.backends import parse_solver_section

    parse_solver_section(config.get("solver"))  # checked now, with the config; resolved by Problem.solver_spec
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
        ranges = {} if ranges is None else ranges
        check(isinstance(ranges, dict), section, f"must be a mapping name -> [low, high], got {ranges!r}")
        unknown = sorted(set(ranges) - set(defaults))
        if unknown:
            raise ConfigError(f"{section}.{unknown[0]}: unknown task parameter (known: {', '.join(defaults)})")
        params = []
        for name, default in defaults.items():
            if name in ranges:
                rng = ranges[name]
                fld = f"{section}.{name}"
                check(isinstance(rng, (list, tuple)) and len(rng) == 2, fld, f"must be a [low, high] pair, got {rng!r}")
                check(all(is_number(v) for v in rng), fld, f"bounds must be numbers, got {rng!r}")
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
    scalars: dict[str, ca.SX] = field(default_factory=dict)  # name -> scalar per trajectory (e.g. cost terms)
    # The same NLP as block calls (problems/blocks.py): lets the solver compile per-block code; g and J
    # above are then its inlined SX evaluation. None: the problem is one SX graph only.
    blocks: "BlockNLP | None" = None
    # (name, start, stop) runs of g for the active-set report; variable-bound groups by name
    constraint_groups: list = field(default_factory=list)
    bound_groups: dict = field(default_factory=dict)
    cost_terms_fn: "ca.Function | None" = None  # (w, tau) -> the problem's cost split
    # (w, tau) -> X_samples, T, U_samples, J, extra_<name>..., scalar_<name>... (named outputs): what the
    # solver evaluates after a solve. None: the solver makes it from the SX fields above. A problem that
    # gives it can leave fields it does not need at build time to `lazy`.
    outputs: "ca.Function | None" = None
    # field name -> () -> value, computed on first access (the field is passed as None): SX graphs that a
    # compiled solver never needs (the inlined block NLP, the 200 samples' inverse dynamics)
    lazy: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        for name in self.lazy:
            given = self.__dict__.get(name)
            if given is not None and not (isinstance(given, dict) and not given):  # None, or an empty default
                raise ValueError(f"Transcription.{name}: given and lazy")
            self.__dict__.pop(name, None)  # so that __getattr__ sees it

    def __getattr__(self, name):
        lazy = self.__dict__.get("lazy")
        if lazy is not None and name in lazy:
            value = lazy[name]()
            setattr(self, name, value)
            return value
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")


class Problem(ABC):
    """A trajectory optimisation problem family, parametrised by the task tau."""

    name: ClassVar[str]
    state_names: list[str]
    control_names: list[str]
    L_T: int
    task_space: TaskSpace
    channel_scales: np.ndarray
    T_scale: float
    cost_scale: float
    extra_names: dict[str, list[str]] = {}  # extras of the transcription -> column names (stored in shards)
    scalar_names: list[str] = []  # per-trajectory scalars of the transcription (shard columns scalar_<name>)

    @abstractmethod
    def transcribe(self) -> Transcription: ...

    @abstractmethod
    def initial_guess(self, tau: np.ndarray) -> np.ndarray: ...

    @abstractmethod
    def guess_from_trajectory(self, tau: np.ndarray, X: np.ndarray, T: float) -> np.ndarray: ...

    def stage_form(self, tr: Transcription):
        """The same NLP in stage order (x_k+1 = F(x_k, u_k), every row in one stage), for a backend that
        needs it (fatrop): a problems.talos_walk.stages.StageNLP-like object, or None (no such form)."""
        return None

    # The problem's own options per backend (problems/backends.py), under the config's problem.solver.options.
    solver_defaults: ClassVar[dict[str, dict]] = {
        "ipopt": {"max_iter": 1000, "tol": 1e-8, "acceptable_tol": 1e-5, "acceptable_iter": 10}}
    # The budget of a guided task's attempts and of a solve from a prediction (None: the backend's
    # max_iter). Those solves are not asked for an infeasibility verdict; a task that fails them
    # is recorded as failed either way, and the budget only bounds what the failure costs.
    guided_max_iter: ClassVar[int | None] = None

    def solver_spec(self) -> dict:
        """The resolved `problem.solver` section: backend, codegen mode and flags, backend options."""
        from gtl_pipeline.problems.backends import parse_solver_section

        return parse_solver_section((getattr(self, "opts", None) or {}).get("solver"))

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

    def channel_weights(self) -> tuple[np.ndarray, float]:
        """(w [p], w_T) = (1 / channel_scales, 1 / T_scale): the one norm of the pipeline.

        A deviation of s_c in state channel c (s_T on T) costs 1. The guided penalty D
        (problems/solver.py) and the training loss (training.py, loss 'problem') both use these
        weights, so ADMM's penalty and the network's fit are the same function. A metric channel
        with s_c = 1 is weighted in the metric's own unit (the swing-up's pole angle, in rad).
        """
        s = np.asarray(self.channel_scales, dtype=float).reshape(-1)
        if s.shape != (self.p,) or not np.all(s > 0) or not float(self.T_scale) > 0:
            raise ValueError(f"{self.name}: channel_scales must be {self.p} positive numbers and T_scale > 0")
        return 1.0 / s, 1.0 / float(self.T_scale)

    def describe(self) -> dict:
        """What a shard records of the problem (the fields of storage.ShardMeta but the iteration)."""
        return {"problem": self.name, "param_names": self.task_space.names, "param_units": self.task_space.units,
                "state_names": list(self.state_names), "control_names": list(self.control_names), "L_T": self.L_T,
                "extra_names": dict(self.extra_names), "scalar_names": list(self.scalar_names),
                "position_names": self.position_names}

    def build(self) -> "ProblemSolver":
        """The NLP, built once (CasADi is imported here, not when a config is parsed)."""
        from gtl_pipeline.problems.solver import ProblemSolver

        return ProblemSolver(self)
