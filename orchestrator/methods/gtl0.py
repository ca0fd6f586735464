"""GTL-0 (the paper's alpha = 0): fresh tasks every iteration, no multipliers.

Iteration 0 is Regression. Iteration k >= 1 solves the guided problems of N fresh tasks with
Z = W^{k-1}(tau) (warm-started from Z), then W^k is fitted on the last `gtl.train_window` iterations
(1 = iteration k only, as in the paper; 0 = all), from W^{k-1} when `gtl.warm_start_network`.
"""
from __future__ import annotations

from gtl_pipeline.checks import check
from orchestrator.tasks import TaskSet

from .base import Method


class GTL0(Method):
    name = "gtl0"

    def check_config(self) -> None:
        check(self.gtl.alpha == 0, "gtl.alpha", f"GTL-0 has alpha = 0 by definition, got {self.gtl.alpha!r}")

    def tasks(self, ctx, k: int) -> TaskSet:
        return self.fresh_tasks(ctx, k)

    def guided(self, k: int) -> bool:
        return k > 0

    def training_iterations(self, k: int) -> list[int]:
        first = 0 if self.gtl.train_window == 0 else max(0, k - self.gtl.train_window + 1)
        return list(range(first, k + 1))

    def init_from(self, k: int) -> int | None:
        return k - 1 if k > 0 and self.gtl.warm_start_network else None
