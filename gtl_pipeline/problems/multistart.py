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

Continuation (``continuation``: at most that many solves; 0 turns it off): where none of the k
starts converged (and they are not already an 'infeasible' verdict, below), the task is approached from a solved one (the nearest neighbour, else the centre
of the task space solved cold) along the straight segment between the two in the task space, each
step warm-started with the previous step's primal-dual iterate; a step that fails is halved
(`continuation_path`). The fraction of the segment that was solved is recorded (``ms_reach``: 1
when the task itself was reached, NaN where no continuation ran): where it stops short, the
optimum's branch ends between the last solved point and the next (a fold, or the edge of the
feasible set), within half a step.

``infeasible: verdicts`` (default ``all``) reads the rule below as "every start that ended with a
verdict, at least two": a start stopped by the iteration limit says nothing either way.
``start_iter`` (default None: the solver's budget) bounds the iterations of each of the k starts
(a start stopped by it is not a verdict on the task).

A task none of whose starts converged, every one of them with a local-infeasibility status of the
solver (`INFEASIBLE_STATUSES`), is recorded as outcome 'infeasible' (X NaN, task kept): Ipopt's
verdict that the constraint violation could not be reduced from any of k diverse starts, not a proof.
The continuation's attempts at the task itself count as starts there; its intermediate points
(other tasks) do not.

Elastic verdict (``elastic``, default false; ``elastic_tol``, default 1e-4): where none of the k
starts converged and the rule above does not say infeasible (``elastic: all``: whether it does or
not), the elastic feasibility problem (problems/elastic.py: the least scaled L1 violation of the
constraint rows, variable bounds hard) is solved from the final iterate of the start that violates
the constraints least. Its minimum violation (scaled inf-norm) decides: above ``elastic_tol`` the task
is 'infeasible' (no continuation is run; where the elastic solve itself did not converge, the
value is recorded but the rule and the continuation decide, as with the option off), with ``ms_violation`` and ``ms_violation_group`` (the index
of the worst constraint group in `elastic.group_names(solver)`) recorded; at or below it, the
original NLP is started from the elastic point (one more start, named 'elastic', with the start
budget ``start_iter``) and the continuation follows if that fails too; such a task is never
'infeasible' (a point within the tolerance exists). The elastic solve's time is the row's too.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from gtl_pipeline.checks import ConfigError

# Ipopt's statuses that say the constraints could not be satisfied (from where it got to)
INFEASIBLE_STATUSES = ("Infeasible_Problem_Detected",)
DEFAULTS = {"k": 3, "x_tol": 0.05, "cost_tol": 1e-3, "perturbation": 0.05, "seed": 0, "continuation": 6,
            "step_iter": 100, "start_iter": None, "infeasible": "all", "elastic": False, "elastic_tol": 1e-4}
INFEASIBLE_RULES = ("all", "verdicts")
ELASTIC_MODES = (False, True, "all")  # off; where the rule gives no verdict; wherever no start converged
MAX_K = 8


def scalar_names(k: int, elastic=False) -> list[str]:
    """Per-trajectory scalars the policy records (NaN where a row was not multi-started); with the
    elastic verdict on, ms_violation and ms_violation_group too (NaN where no elastic solve ran)."""
    names = ["ms_starts", "ms_converged", "ms_distinct", "ms_first_gap", "ms_reach"] + [f"ms_cost_{i}" for i in range(k)]
    return names + (["ms_violation", "ms_violation_group"] if elastic else [])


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
    if out["infeasible"] not in INFEASIBLE_RULES:
        raise ConfigError(f"problem.multistart.infeasible: must be one of {', '.join(INFEASIBLE_RULES)}, "
                          f"got {out['infeasible']!r}")
    if not any(out["elastic"] is m or (isinstance(m, str) and out["elastic"] == m) for m in ELASTIC_MODES):
        raise ConfigError(f"problem.multistart.elastic: must be false, true or 'all', got {out['elastic']!r}")
    v = out["elastic_tol"]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
        raise ConfigError(f"problem.multistart.elastic_tol: must be a number > 0, got {v!r}")
    for key, low in (("seed", None), ("continuation", 0), ("step_iter", 1), ("start_iter", 1)):
        v = out[key]
        if key == "start_iter" and v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, int) or (low is not None and v < low):
            raise ConfigError(f"problem.multistart.{key}: must be an integer{f' >= {low}' if low is not None else ''}, "
                              f"got {v!r}")
    return out


@dataclass
class MultiStart:
    """The spread of one task's multi-start."""

    starts: list[str]
    costs: list[float]  # NaN where the start failed
    statuses: list[str]
    distinct: list[float]  # best cost of each distinct optimum, ascending
    best: int  # index of the kept start (-1: none converged)
    reach: float = math.nan  # fraction of the continuation segment solved (NaN: no continuation ran)
    iterations: list[int] | None = None  # per start
    rule: str = "all"  # INFEASIBLE_RULES: when a task with no converged start is 'infeasible'
    elastic_on: bool = False  # the spec's elastic verdict is on (the ms_violation columns exist)
    violation: float = math.nan  # the elastic solve's minimum violation (NaN: none ran)
    elastic_tol: float = math.nan
    violation_group: int = -1  # index of the worst group in elastic.group_names (-1: none)
    elastic: object = None  # the ElasticResult, where one ran (groups, raw values, time)
    elastic_decides: bool = False  # it ran and is conclusive: a point within elastic_tol, or a converged minimum

    @property
    def converged(self) -> int:
        return int(sum(math.isfinite(c) for c in self.costs))

    @property
    def infeasible(self) -> bool:
        """No start converged and 'all': every start ended infeasible; 'verdicts': every start that
        ended with a verdict did (the ones stopped by the iteration limit gave none), at least two."""
        if self.converged != 0 or not self.statuses:
            return False
        if self.elastic_decides:  # a conclusive elastic solve: its minimum violation is the verdict
            return self.violation > self.elastic_tol
        if self.rule == "verdicts":
            verdicts = [s for s in self.statuses if s != "Maximum_Iterations_Exceeded"]
            return len(verdicts) >= 2 and all(s in INFEASIBLE_STATUSES for s in verdicts)
        return all(s in INFEASIBLE_STATUSES for s in self.statuses)

    @property
    def first_gap(self) -> float:
        """(J of the first start - best J) / best J; NaN when the first start or all failed."""
        if self.best < 0 or not math.isfinite(self.costs[0]):
            return math.nan
        b = self.costs[self.best]
        return (self.costs[0] - b) / abs(b) if b != 0 else math.nan

    def scalars(self, k: int) -> dict[str, float]:
        d = {"ms_starts": float(len(self.starts)), "ms_converged": float(self.converged),
             "ms_distinct": float(len(self.distinct)), "ms_first_gap": self.first_gap, "ms_reach": self.reach}
        d.update({f"ms_cost_{i}": (self.costs[i] if i < len(self.costs) else math.nan) for i in range(k)})
        if self.elastic_on:
            d["ms_violation"] = self.violation
            d["ms_violation_group"] = float(self.violation_group) if self.violation_group >= 0 else math.nan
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


def continuation_path(solver, tau, anchor, max_solves: int, min_step: float = 1 / 16, step_iter: int | None = None):
    """Solve tau by continuation from a solved anchor (tau_a, X_a, T_a), or from None (the centre of
    the task space, solved cold). tau(alpha) = tau_a + alpha (tau - tau_a); each step starts from the
    previous converged step's primal-dual iterate; a failed step is halved, a converged one grows by
    half (at most to the task). At most ``max_solves`` solves, the anchor's included. ``step_iter``
    bounds the iterations of the intermediate steps (a warm step converges in 10-20; one that needs
    more is a step too long); the attempts at the task itself have the solver's full budget, so
    their status is a verdict on the task.

    Returns (attempts at the task itself, alpha reached, every result): the last attempt converged
    when alpha reached is 1."""
    pb = solver.problem
    ts = pb.task_space
    tau = np.asarray(tau, float)
    if anchor is None:
        tau_a = 0.5 * (np.asarray(ts.low, float) + np.asarray(ts.high, float))
        prev = solver.solve(tau_a, start="continuation")
    else:
        tau_a = np.asarray(anchor[0], float)
        prev = solver.solve(tau_a, x0=pb.guess_from_trajectory(tau_a, anchor[1], anchor[2]), start="continuation")
    every, at_task = [prev], []
    if not prev.success:
        return at_task, math.nan, every
    alpha, step = 0.0, 0.5
    while len(every) < max_solves and alpha < 1.0 and step >= min_step:
        a = min(1.0, alpha + step)
        budget = {} if a == 1.0 or step_iter is None else {"max_iter": int(step_iter)}
        r = solver.solve(tau_a + a * (tau - tau_a), warm=prev, warm_duals=True, start="continuation", **budget)
        every.append(r)
        if a == 1.0:
            at_task.append(r)
        if r.success:
            alpha, prev, step = a, r, step * 1.5
        else:
            step /= 2
    return at_task, alpha, every


def solve_multistart(solver, tau, spec: dict, neighbours=()):
    """k starts of the original NLP for one task: (kept SolveResult, MultiStart).

    The kept result is the converged one of least cost (its start names the start kind 'cold'; the
    CPU / wall time of every start is added to it, as the ladder does for its fallbacks). None
    converged: the last result, outcome 'infeasible' (X NaN) when every start ended infeasible (or,
    with ``elastic`` on, when the elastic solve's minimum violation exceeds ``elastic_tol``)."""
    pb = solver.problem
    starts = start_points(pb, tau, int(spec["k"]), neighbours, float(spec["perturbation"]), int(spec["seed"]))
    budget = {} if spec.get("start_iter") is None else {"max_iter": int(spec["start_iter"])}
    results = [solver.solve(tau, x0=x0, start="cold", **budget) for _, x0 in starts]
    names = [n for n, _ in starts]
    reach, spent = math.nan, []
    n_cont = int(spec.get("continuation", 0))
    rule = str(spec.get("infeasible", "all"))
    verdict = MultiStart(names, [math.nan] * len(results), [r.status for r in results], [], -1, rule=rule).infeasible
    mode, tol = spec.get("elastic", False), float(spec.get("elastic_tol", DEFAULTS["elastic_tol"]))
    er, group, el_time, decides = None, -1, (0.0, 0.0), False
    if mode and not any(r.success for r in results) and (not verdict or mode == "all"):
        from gtl_pipeline.problems import elastic  # CasADi: imported where it runs, not when a config is parsed

        w0, i0 = elastic.least_infeasible(solver, tau, results)
        er = elastic.solve_elastic(solver, tau, w0, start=names[i0] if i0 >= 0 else "cold")
        el_time = (er.solve_time_s, er.wall_time_s)
        if er.worst_group is not None:
            group = elastic.group_names(solver).index(er.worst_group)
        if er.violation <= tol:  # a point within the tolerance: the original NLP from there
            verdict, decides = False, True
            results.append(solver.solve(tau, x0=er.w, start="cold", **budget))
            names.append("elastic")
        elif er.converged and math.isfinite(er.violation):  # a minimum of the violation above it: infeasible
            verdict, decides = True, True
        # else (the elastic solve stopped early or failed): inconclusive, the rule and the continuation as off
    if n_cont > 0 and not any(r.success for r in results) and not verdict:
        # none converged and the starts do not agree that it is infeasible: approach it from a solved task
        near = nearest(tau, list(neighbours), pb.task_space.low, pb.task_space.high, 1)
        at_task, reach, every = continuation_path(solver, tau, near[0] if near else None, n_cont,
                                                  step_iter=spec.get("step_iter"))
        spent = [r for r in every if not any(r is a for a in at_task)]
        results += at_task
        names += ["continuation"] * len(at_task)
    costs = [float(r.cost) if r.success and math.isfinite(r.cost) else math.nan for r in results]
    finite = [i for i, c in enumerate(costs) if math.isfinite(c)]
    best = min(finite, key=lambda i: costs[i]) if finite else -1
    ms = MultiStart(names, costs, [r.status for r in results],
                    distinct_optima(pb, results, float(spec["x_tol"]), float(spec["cost_tol"])), best, reach,
                    [int(r.iterations) for r in results], str(spec.get("infeasible", "all")), bool(mode),
                    er.violation if er is not None else math.nan, tol, group, er, decides)
    kept = results[best] if best >= 0 else results[-1]
    kept = replace(kept, start="cold", solve_time_s=sum(r.solve_time_s for r in results + spent) + el_time[0],
                   wall_time_s=sum(r.wall_time_s for r in results + spent) + el_time[1],
                   scalars={**kept.scalars, **ms.scalars(int(spec["k"]))})
    if ms.infeasible:
        kept = replace(kept, outcome="infeasible", X=np.full_like(kept.X, np.nan), U=np.full_like(kept.U, np.nan),
                       T=math.nan, cost=math.nan, w=None, lam_g=None, lam_x=None,
                       extras={k: np.full_like(v, np.nan) for k, v in kept.extras.items()},
                       scalars={**{k: math.nan for k in kept.scalars if not k.startswith("ms_")},
                                **ms.scalars(int(spec["k"]))})
    return kept, ms
