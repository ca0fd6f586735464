"""Plan a whole walk of the optimum: a fallback where a step's solve fails, transition steps where the task changes.

Each task of a walk has its periodic optimum (the problem's step, whose post-impact state mirrored
is its own initial state). Executed one after the other, periodic optima of different tasks do not
meet: the state where one step ends is not the state where the next one starts. And a solve that
did not converge is no plan at all. `plan_walk` turns a task sequence into steps that can be
executed, and records what it did on each step (`PlannedStep.fallback`, `.requested`,
`.transition`):

1. **Fallback for a failed solve** (``fallback=True``): the task is approached by continuation
   (`problems.multistart.continuation_path`: warm-started solves along the straight segment in the
   task space) from the task executed before it (its periodic optimum), or, for the first step,
   from the same task with the ``free`` parameters at the centre of their ranges (the patient and
   everything else unchanged). Where the continuation reaches the task, that optimum is the plan
   ("continuation"); where it stops short at a fraction alpha of the segment, the plan is the
   optimum of the task reached, tau_prev + alpha (tau - tau_prev): the nearest step towards the
   request that could be solved ("nearest"; `requested` keeps the task asked for, `tau` the one
   planned); where nothing beyond the previous task was solved, the previous step is repeated
   ("repeat"). A first step whose anchor does not solve either stays unconverged ("none"): the
   executor refuses it (`walk.UnconvergedPlan`).
2. **Transition steps** (``transitions=True``): where the executed task changes, step k is solved
   as the same NLP with its initial state fixed to the state where step k-1 ends (the start of the
   previous task's periodic orbit: q0 = mirror(q_N), v0 = mirror(v+) of step k-1) and its final
   state fixed to the end of task k's own periodic optimum, the periodicity rows released
   (`transition_bounds`): a step of task k that joins the two orbits. After it the robot is on task
   k's periodic orbit, so that a next step of the same task is the periodic optimum itself and every
   step starts exactly where the previous one ended. Warm-started from task k's periodic optimum
   (~1-2 CPU s). A transition that does not converge is not executed. With
   ``failed_transition='repeat'`` (the default since 2026-12-22) the step before is repeated
   instead ("transition failed; repeat"): the robot stays on the orbit it is on, the request is
   recorded, and the next step tries the change again from there. With 'blend' (the earlier
   behaviour) the new task's periodic optimum is executed with the executor's position blend
   ("transition failed"): a jump between orbits that do not meet. Of the 9 walks with a failed
   transition over five walk seeds (docs/simulation.md), 'blend' walked 2, 'repeat' 4, none lost.
"""
from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Mapping, Sequence

import numpy as np

from gtl_pipeline.robots.mirror import mirror_q

from .walk import NJ, PlannedStep

PERIODIC_ROWS = ("periodicity", "impact_periodicity")
FAILED_TRANSITION = ("blend", "repeat")  # what a walk executes where a transition step does not converge
DEFAULT_FREE = ("step_length", "duration")


def transition_bounds(problem, tr, tau, start: np.ndarray, end: np.ndarray | None, *,
                      start_tolerance: float = 1e-6, release_at_start: Sequence[str] = ()):
    """(lbw, ubw, lbg, ubg) of the walking NLP for a step from state `start` [24] (q0, v0 of the
    step) to the state `end` [24] where the next step starts (in this step's left-stance frame: the
    mirror of q_N and of the joint part of v+), the periodicity rows released. `end` None: the end
    is free (only the task's rows). `start_tolerance`: how far outside the variable bounds the start
    may be and still be clipped into them (a measured state, replan.py); beyond it a ValueError.
    `release_at_start`: row groups whose knot-0 rows are released (rows that the fixed start alone
    decides, such as the trailing foot's lift: a measured start may violate them, and no other
    variable can change them)."""
    lbw, ubw, lbg, ubg = (np.array(b, float, copy=True) for b in tr.bounds(tau))
    N, P = problem.N, problem.PER_KNOT
    iT = (N + 1) * P
    start = np.asarray(start, float)
    fixed_start = {i: start[i] for i in range(2 * NJ)}  # q0, v0 (knot 0)
    fixed_end = {}
    if end is not None:
        end = np.asarray(end, float)
        fixed_end = {**{N * P + j: mirror_q(end[:NJ])[j] for j in range(NJ)},  # q_N
                     **{iT + 1 + 6 + j: mirror_q(end[NJ:2 * NJ])[j] for j in range(NJ)}}  # v+ (joints)
    for fixed, tol, what in ((fixed_start, start_tolerance, "start"), (fixed_end, 1e-6, "end")):
        if not fixed:
            continue
        idx = np.fromiter(fixed, int)
        val = np.fromiter(fixed.values(), float)
        if not np.all(np.isfinite(val)):
            raise ValueError(f"the {what} state is not finite")
        out = np.maximum(lbw[idx] - val, val - ubw[idx])
        if np.any(out > tol):
            raise ValueError(f"the {what} state is {out.max():.2g} outside the NLP's variable bounds")
        val = np.clip(val, lbw[idx], ubw[idx])  # a solver's iterate sits within ~1e-8 of its bounds, either side
        lbw[idx] = ubw[idx] = val
    released = 0
    for name, a, b in tr.constraint_groups:
        if name in PERIODIC_ROWS:
            lbg[a:b], ubg[a:b] = -np.inf, np.inf
            released += b - a
    if released != 2 * NJ:
        raise ValueError(f"expected {2 * NJ} periodicity rows, found {released}")
    first = {}
    for name, a, b in tr.constraint_groups:  # rows come knot by knot: a group's first rows are knot 0's
        first.setdefault(name, (a, b))
    missing = [n for n in release_at_start if n not in first]
    if missing:
        raise ValueError(f"no row groups {missing} in the NLP")
    for n in release_at_start:
        a, b = first[n]
        lbg[a:b], ubg[a:b] = -np.inf, np.inf
    return lbw, ubw, lbg, ubg


def _task_vec(problem, task: Mapping[str, float]) -> np.ndarray:
    return np.array([float(task[n]) for n in problem.task_space.names])


def _task_dict(problem, tau: np.ndarray) -> dict[str, float]:
    return dict(zip(problem.task_space.names, np.asarray(tau, float).tolist()))


class WalkPlanner:
    """Plans walks of one problem (the NLP built once); see the module docstring."""

    def __init__(self, problem, *, fallback: bool = True, transitions: bool = True,
                 free: Sequence[str] = DEFAULT_FREE, continuation: int = 6, step_iter: int = 100,
                 failed_transition: str = "repeat"):
        self.problem = problem
        self.fallback, self.transitions = bool(fallback), bool(transitions)
        if failed_transition not in FAILED_TRANSITION:
            raise ValueError(f"failed_transition must be one of {', '.join(FAILED_TRANSITION)}, got {failed_transition!r}")
        self.failed_transition = failed_transition
        unknown = [n for n in free if n not in problem.task_space.names]
        if unknown:
            raise ValueError(f"free parameters {unknown} are not in the task space")
        self.free = tuple(free)
        self.continuation, self.step_iter = int(continuation), int(step_iter)
        self._solver = None
        self.cpu_s: list[float] = []  # every solve's CPU s (periodic, fallback and transition solves)
        self._memo: dict[tuple, PlannedStep] = {}

    @property
    def solver(self):
        if self._solver is None:
            self._solver = self.problem.build()
        return self._solver

    def periodic(self, task: Mapping[str, float]) -> PlannedStep:
        """The task's periodic optimum (a cold solve; a walk that repeats a task solves it once)."""
        tau = _task_vec(self.problem, task)
        key = tuple(tau.tolist())
        if key not in self._memo:
            res = self.solver.solve(tau)
            self.cpu_s.append(res.solve_time_s)
            self._memo[key] = PlannedStep.from_solution(task, res)
        return self._memo[key]

    # ------------------------------------------------------------------ fallback
    def recover(self, task: Mapping[str, float], previous: PlannedStep | None,
                failed: PlannedStep | None = None) -> PlannedStep:
        """An executable periodic step for a task whose cold solve (`failed`) did not converge
        (module docstring, 1)."""
        from gtl_pipeline.problems.multistart import continuation_path

        pb, solver = self.problem, self.solver
        tau = _task_vec(pb, task)
        if previous is not None:
            tau_a, X_a, T_a = _task_vec(pb, previous.tau), previous.X, previous.T
        else:  # the first step: the same task with the free parameters at the centre of their ranges
            ts = pb.task_space
            tau_a = tau.copy()
            for n in self.free:
                i = ts.names.index(n)
                tau_a[i] = 0.5 * (ts.low[i] + ts.high[i])
            r0 = solver.solve(tau_a)
            self.cpu_s.append(r0.solve_time_s)
            if not r0.success:
                return replace(failed or self.periodic(task), fallback="none", requested=dict(task))
            X_a, T_a = r0.X, r0.T
        at_task, alpha, every = continuation_path(solver, tau, (tau_a, X_a, T_a), self.continuation,
                                                  step_iter=self.step_iter)
        self.cpu_s.extend(r.solve_time_s for r in every)
        ok = [r for r in every if r.success]
        if at_task and at_task[-1].success:
            return PlannedStep.from_solution(task, at_task[-1], source="optimum (continuation)").with_record(
                fallback="continuation", requested=dict(task))
        if ok and math.isfinite(alpha) and alpha > 0:
            planned = _task_dict(pb, tau_a + alpha * (tau - tau_a))
            return PlannedStep.from_solution(planned, ok[-1], source=f"optimum (nearest, alpha {alpha:.3f})").with_record(
                fallback=f"nearest alpha={alpha:.3f}", requested=dict(task))
        if previous is not None:
            return replace(previous, fallback="repeat", requested=dict(task), transition=False)
        if ok:  # the first step: only its anchor solved
            return PlannedStep.from_solution(_task_dict(pb, tau_a), ok[0], source="optimum (anchor)").with_record(
                fallback="nearest alpha=0.000", requested=dict(task))
        return replace(failed or self.periodic(task), fallback="none", requested=dict(task))

    # ------------------------------------------------------------------ transitions
    def transition(self, previous: PlannedStep, step: PlannedStep) -> PlannedStep | None:
        """Step `step`'s task from where `previous` (a periodic step) ends to `step`'s own periodic
        end (module docstring, 2); None where it does not converge."""
        pb, solver = self.problem, self.solver
        tau = _task_vec(pb, step.tau)
        bounds = transition_bounds(pb, solver.tr, tau, previous.X[0], step.X[0])
        res = solver.solve(tau, x0=pb.guess_from_trajectory(tau, step.X, step.T), bounds=bounds, start="transition")
        self.cpu_s.append(res.solve_time_s)
        if not res.success:
            return None
        out = PlannedStep.from_solution(step.tau, res, source="optimum (transition)")
        return out.with_record(fallback=step.fallback, requested=step.requested, transition=True)

    # ------------------------------------------------------------------ walks
    def plan_walk(self, tasks: Sequence[Mapping[str, float]],
                  periodic: Sequence[PlannedStep] | None = None, log=None) -> list[PlannedStep]:
        """The executed steps of a walk. `periodic`: the tasks' periodic optima already solved (cold
        solves of these very tasks, e.g. a cache); else they are solved here."""
        if periodic is not None and len(periodic) != len(tasks):
            raise ValueError("periodic: one solved step per task")
        out: list[PlannedStep] = []
        orbit: PlannedStep | None = None  # the periodic step whose orbit the robot is on
        for k, task in enumerate(tasks):
            c0 = time.process_time()
            p = self.periodic(task) if periodic is None else periodic[k]
            if not p.converged and self.fallback:
                p = self.recover(task, orbit, p)
            step, joined = p, True
            if (self.transitions and orbit is not None and p.converged and
                    not np.array_equal(orbit.X[0], p.X[0])):
                t = self.transition(orbit, p)
                joined = t is not None
                if joined:
                    step = t
                elif self.failed_transition == "repeat":  # stay on the orbit the robot is on
                    step = replace(orbit, fallback=(p.fallback + "; " if p.fallback else "") + "transition failed; repeat",
                                   requested=dict(p.requested or task), transition=False)
                else:
                    step = replace(p, fallback=(p.fallback + "; " if p.fallback else "") + "transition failed")
            if p.converged and (joined or self.failed_transition == "blend"):
                orbit = p
            out.append(step)
            if log is not None:
                log(f"step {k}: {'transition' if step.transition else 'periodic'}"
                    f"{', ' + step.fallback if step.fallback else ''}; converged {step.converged}; "
                    f"{time.process_time() - c0:.1f} CPU s")
        return out


def plan_summary(steps: Sequence[PlannedStep]) -> dict:
    """Counts of what plan_walk did over a walk's steps."""
    fb = [s.fallback for s in steps]
    return {"steps": len(steps), "transitions": int(sum(bool(s.transition) for s in steps)),
            "transitions_failed": int(sum("transition failed" in f for f in fb)),
            "fallback_continuation": int(sum(f.startswith("continuation") for f in fb)),
            "fallback_nearest": int(sum(f.startswith("nearest") for f in fb)),
            "fallback_repeat": int(sum(f.startswith("repeat") for f in fb)),
            "unconverged": int(sum(not s.converged for s in steps))}
