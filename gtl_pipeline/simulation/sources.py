"""Where a walk's steps come from: the problem's own optimum, or a planner (raw or repaired).

Each source turns one task dict into a `PlannedStep`:
- `OptimumSource`: a cold solve of the original NLP with the project's solver (the reference that
  should walk); whole walks through `walk_plan.WalkPlanner` (fallbacks for failed solves,
  transition steps between tasks).
- `PlannerSource`: `Planner.plan(task, repair=..., repair_iterations=K)`: the network's prediction
  with the torques and base motion at its lifted guess, or its bounded repair, step by step.
- `RepairedWalkSource`: the repaired predictions as the periodic steps of a whole walk planned as the
  optimum's are (`WalkPlanner.plan_walk(periodic=...)`: a failed repair falls back, a task change
  gets a transition step): the like-for-like comparison with `OptimumSource`.
"""
from __future__ import annotations

import time
from typing import Mapping

from .walk import PlannedStep


class OptimumSource:
    """The optimum of each task. A walk (`plan_walk`, what `runner.run_walk` calls) is planned by
    `walk_plan.WalkPlanner`: a failed solve falls back (continuation from the previous step, the
    nearest solvable task, or the previous step repeated) and a task change gets a transition
    step; `fallback=False, transitions=False` executes the tasks' periodic optima as solved."""

    name = "optimum"
    allow_unconverged = False  # the executor refuses a failed solve (walk.UnconvergedPlan)

    def __init__(self, problem, fallback: bool = True, transitions: bool = True):
        from .walk_plan import WalkPlanner

        self.problem = problem
        self.walks = WalkPlanner(problem, fallback=fallback, transitions=transitions)

    @property
    def cpu_s(self) -> list[float]:
        return self.walks.cpu_s

    def __call__(self, task: Mapping[str, float]) -> PlannedStep:
        """The task's periodic optimum, a cold solve (memoised: a walk that repeats a task solves it once)."""
        return self.walks.periodic(task)

    def plan_walk(self, tasks) -> list[PlannedStep]:
        return self.walks.plan_walk(tasks)


class PlannerSource:
    allow_unconverged = True  # a bounded repair is executed as it ends: the repair itself is what is measured

    def __init__(self, planner, repair: bool = False, repair_iterations: int = 5, name: str | None = None):
        self.planner, self.repair, self.K = planner, bool(repair), int(repair_iterations)
        self.name = name or ("repaired" if repair else "predicted")
        self.cpu_s: list[float] = []
        self.converged: list[bool] = []

    def __call__(self, task: Mapping[str, float]) -> PlannedStep:
        c0 = time.process_time()
        step = self.planner.plan(dict(task), repair=self.repair, repair_iterations=self.K)
        self.cpu_s.append(time.process_time() - c0)
        if self.repair:
            self.converged.append(bool(step.converged))
        return PlannedStep.from_step(step, source=self.name)


class RepairedWalkSource(PlannerSource):
    """Repaired predictions, whole walks planned by `walk_plan.WalkPlanner` from them: each task's
    periodic step is the planner's repair (not a cold solve), then the same fallbacks and transition
    steps as the optimum's walks get, solved by the planner's problem. A step still unconverged after
    the fallback is executed as it ends (as PlannerSource's repairs are; the optimum's is refused)."""

    def __init__(self, planner, repair_iterations: int = 150, name: str | None = None, **walk_kw):
        super().__init__(planner, repair=True, repair_iterations=repair_iterations,
                         name=name or "repaired (walks planned)")
        from .walk_plan import WalkPlanner

        self.walks = WalkPlanner(planner.problem, **walk_kw)

    def plan_walk(self, tasks) -> list[PlannedStep]:
        periodic = [self(t) for t in tasks]
        return self.walks.plan_walk(tasks, periodic=periodic)
