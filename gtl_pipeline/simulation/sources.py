"""Where a walk's steps come from: the problem's own optimum, or a planner (raw or repaired).

Each source turns one task dict into a `PlannedStep`:
- `OptimumSource`: a cold solve of the original NLP with the project's solver (the reference that
  should walk; a solve that does not converge is still executed and recorded as not converged).
- `PlannerSource`: `Planner.plan(task, repair=..., repair_iterations=K)`: the network's prediction
  with the torques and base motion at its lifted guess, or its bounded repair.
"""
from __future__ import annotations

import time
from typing import Mapping

import numpy as np

from .walk import PlannedStep


class OptimumSource:
    name = "optimum"

    def __init__(self, problem):
        self.problem = problem
        self._solver = None
        self.cpu_s: list[float] = []
        self._memo: dict[tuple, PlannedStep] = {}  # a walk that repeats a task solves it once

    def __call__(self, task: Mapping[str, float]) -> PlannedStep:
        if self._solver is None:
            self._solver = self.problem.build()
        tau = np.array([float(task[n]) for n in self.problem.task_space.names])
        key = tuple(tau.tolist())
        if key not in self._memo:
            res = self._solver.solve(tau)
            self.cpu_s.append(res.solve_time_s)
            self._memo[key] = PlannedStep.from_solution(task, res, source=self.name)
        return self._memo[key]


class PlannerSource:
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
