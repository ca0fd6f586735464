"""Multi-start policy for the ORIGINAL problem's solves: k diverse starts, the best-cost optimum kept.

An interior-point solve returns whichever local optimum its start leads to; the target X of a task
must not depend on that luck (issue 16). For one task the policy solves the original NLP from up to
``k`` starts, in this order:

1. the problem's cold guesses (`problem.initial_guesses(tau)` where the problem has several:
   walking gives the half-sitting guess and the IK of a geometric step; else `initial_guess`);
2. the optima of the nearest already-solved tasks (``neighbours``: (tau, X, T) of this shard's
   earlier tasks, nearest first in the task space normalised by its ranges), lifted by
   `problem.guess_from_trajectory`;
3. if starts are still missing, the first cold guess with its joint positions perturbed (seeded).

The converged optima are grouped into distinct ones (norm-inf distance of their joint-position
samples above ``x_tol`` rad, or relative cost difference above ``cost_tol``); the best cost is the
target. The spread (per-start costs, number of distinct optima, the first start's gap to the best)
goes into the result's scalars (`SCALARS`).

A task none of whose starts converged, every one of them with a local-infeasibility status of the
solver (`INFEASIBLE_STATUSES`), is recorded as outcome 'infeasible' (X NaN, task kept): Ipopt's
verdict that the constraint violation could not be reduced from any of k diverse starts, not a proof.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from gtl_pipeline.checks import ConfigError

# Ipopt's statuses that say the constraints could not be satisfied (from where it got to)
INFEASIBLE_STATUSES = ("Infeasible_Problem_Detected",)
DEFAULTS = {"k": 3, "x_tol": 0.05, "cost_tol": 1e-3, "perturbation": 0.05, "seed": 0}
MAX_K = 8


def scalar_names(k: int) -> list[str]:
    """Per-trajectory scalars the policy records (NaN where a row was not multi-started)."""
    return ["ms_starts", "ms_converged", "ms_distinct", "ms_first_gap"] + [f"ms_cost_{i}" for i in range(k)]


def parse(section) -> dict | None:
    """problem.multistart: None / false (one start) or {k, x_tol, cost_tol, perturbation, seed}."""
    if section in (None, False):
        return None
    if section is True:
        section = {}
    if not isinstance(section, dict):
        raise ConfigError(f"problem.multistart: must be a mapping {{k, x_tol, cost_tol}} or null, got {section!r}")
    unknown = sorted(set(section) - set(DEFAULTS))
    if unknown:
        raise ConfigError(f"problem.multistart.{unknown[0]}: unknown key (allowed: {', '.join(DEFAULTS)})")
    out = {**DEFAULTS, **section}
    k = out["k"]
    if not (isinstance(k, int) and not isinstance(k, bool) and 1 <= k <= MAX_K):
        raise ConfigError(f"problem.multistart.k: must be an integer in [1, {MAX_K}], got {k!r}")
    for key in ("x_tol", "cost_tol", "perturbation"):
        v = out[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= 0):
            raise ConfigError(f"problem.multistart.{key}: must be a number >= 0, got {v!r}")
    if isinstance(out["seed"], bool) or not isinstance(out["seed"], int):
        raise ConfigError(f"problem.multistart.seed: must be an integer, got {out['seed']!r}")
    return out


@dataclass
class MultiStart:
    """The spread of one task's multi-start."""

    starts: list[str]
    costs: list[float]  # NaN where the start failed
    statuses: list[str]
    distinct: list[float]  # best cost of each distinct optimum, ascending
    best: int  # index of the kept start (-1: none converged)

    @property
    def converged(self) -> int:
        return int(sum(math.isfinite(c) for c in self.costs))

    @property
    def infeasible(self) -> bool:
        return self.converged == 0 and all(s in INFEASIBLE_STATUSES for s in self.statuses)

    @property
    def first_gap(self) -> float:
        """(J of the first start - best J) / best J; NaN when the first start or all failed."""
        if self.best < 0 or not math.isfinite(self.costs[0]):
            return math.nan
        b = self.costs[self.best]
        return (self.costs[0] - b) / abs(b) if b != 0 else math.nan

    def scalars(self, k: int) -> dict[str, float]:
        d = {"ms_starts": float(len(self.starts)), "ms_converged": float(self.converged),
             "ms_distinct": float(len(self.distinct)), "ms_first_gap": self.first_gap}
        d.update({f"ms_cost_{i}": (self.costs[i] if i < len(self.costs) else math.nan) for i in range(k)})
        return d


def nearest(tau, neighbours, low, high, n: int) -> list[tuple]:
    """The n neighbours (tau, X, T) nearest to tau in the task space normalised by its ranges."""
    if not neighbours or n <= 0:
        return []
    span = np.where(np.asarray(high) > np.asarray(low), np.asarray(high) - np.asarray(low), 1.0)
    d = [float(np.linalg.norm((np.asarray(t) - np.asarray(tau)) / span)) for t, _, _ in neighbours]
    return [neighbours[i] for i in np.argsort(d, kind="stable")[:n]]


def start_points(problem, tau, k: int, neighbours=(), perturbation=0.05, seed=0) -> list[tuple[str, np.ndarray]]:
    """Up to k (name, x0) starts: cold guesses, the nearest neighbours' optima, perturbed cold guesses."""
    guesses = getattr(problem, "initial_guesses", None)
    cold = list(guesses(tau).items()) if guesses is not None else [("cold", problem.initial_guess(tau))]
    out = [(f"cold:{n}", x) for n, x in cold][:k]
    ts = problem.task_space
    for t, X, T in nearest(tau, list(neighbours), ts.low, ts.high, k - len(out)):
        out.append(("neighbour", problem.guess_from_trajectory(tau, X, T)))
    rng = np.random.default_rng([int(seed), *np.round(np.asarray(tau, float) * 1e6).astype(np.int64) % (2 ** 31)])
    base = cold[0][1]
    n_q = getattr(problem, "PER_KNOT", None)
    while len(out) < k:
        x = np.array(base, float, copy=True)
        if n_q is not None and hasattr(problem, "N"):  # joint positions of every knot (walking layout)
            for kk in range(problem.N + 1):
                x[kk * n_q: kk * n_q + 12] += rng.normal(scale=perturbation, size=12)
        else:
            x = x + rng.normal(scale=perturbation, size=x.shape)
        out.append(("perturbed", x))
    return out


def _positions(problem, X):
    """The joint-position channels of samples X (the first half of the states)."""
    return np.asarray(X, float)[:, : problem.p // 2]


def distinct_optima(problem, results, x_tol: float, cost_tol: float) -> list[float]:
    """Best cost of each group of converged results that are the same optimum (greedy, by cost)."""
    ok = sorted((r for r in results if r.success and math.isfinite(r.cost)), key=lambda r: r.cost)
    reps: list = []
    for r in ok:
        same = any(np.max(np.abs(_positions(problem, r.X) - _positions(problem, s.X))) <= x_tol
                   and abs(r.cost - s.cost) <= cost_tol * max(abs(s.cost), 1e-12) for s in reps)
        if not same:
            reps.append(r)
    return [float(r.cost) for r in reps]


def solve_multistart(solver, tau, spec: dict, neighbours=()):
    """k starts of the original NLP for one task: (kept SolveResult, MultiStart).

    The kept result is the converged one of least cost (its start names the start kind 'cold'; the
    CPU / wall time of every start is added to it, as the ladder does for its fallbacks). None
    converged: the last result, outcome 'infeasible' (X NaN) when every start ended infeasible."""
    pb = solver.problem
    starts = start_points(pb, tau, int(spec["k"]), neighbours, float(spec["perturbation"]), int(spec["seed"]))
    results = [solver.solve(tau, x0=x0, start="cold") for _, x0 in starts]
    costs = [float(r.cost) if r.success and math.isfinite(r.cost) else math.nan for r in results]
    finite = [i for i, c in enumerate(costs) if math.isfinite(c)]
    best = min(finite, key=lambda i: costs[i]) if finite else -1
    ms = MultiStart([n for n, _ in starts], costs, [r.status for r in results],
                    distinct_optima(pb, results, float(spec["x_tol"]), float(spec["cost_tol"])), best)
    kept = results[best] if best >= 0 else results[-1]
    kept = replace(kept, solve_time_s=sum(r.solve_time_s for r in results),
                   wall_time_s=sum(r.wall_time_s for r in results),
                   scalars={**kept.scalars, **ms.scalars(int(spec["k"]))})
    if ms.infeasible:
        kept = replace(kept, outcome="infeasible", X=np.full_like(kept.X, np.nan), U=np.full_like(kept.U, np.nan),
                       T=math.nan, cost=math.nan, w=None, lam_g=None, lam_x=None,
                       extras={k: np.full_like(v, np.nan) for k, v in kept.extras.items()},
                       scalars={**{k: math.nan for k in kept.scalars if not k.startswith("ms_")},
                                **ms.scalars(int(spec["k"]))})
    return kept, ms
