"""Regression: fit W on original optima only. Each iteration adds fresh tasks (no guidance), and W^k is
fitted from scratch on every optimum so far: iteration k is the equal-data control of GTL-0's W^k."""
from __future__ import annotations

from orchestrator.tasks import TaskSet

from .base import Method


class Regression(Method):
    name = "regression"

    def tasks(self, ctx, k: int) -> TaskSet:
        return self.fresh_tasks(ctx, k)

    def training_iterations(self, k: int) -> list[int]:
        return list(range(k + 1))

    def label(self, k: int) -> str:
        return "regression" if k == 0 else f"regression_iter{k}"
