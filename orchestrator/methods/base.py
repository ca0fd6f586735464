"""The method interface (see the package docstring) and the iteration loop every method shares."""
from __future__ import annotations

from abc import ABC, abstractmethod

from gtl_pipeline.checks import ConfigError


class Method(ABC):
    """Decides what iteration k does; `orchestrator.iteration.run_iteration` runs the stages.

    Every method takes the `orchestrator.run.Run` as `run` (named `ctx` in older code)."""

    name: str

    def __init__(self, cfg):
        self.cfg = cfg
        self.gtl = cfg.gtl

    def check_config(self) -> None:
        """Refuse settings that contradict the method (raise ConfigError naming the field)."""

    @abstractmethod
    def tasks(self, ctx, k: int):
        """The TaskSet iteration k solves (ids, tau, multipliers); may read earlier iterations."""

    def guided(self, k: int) -> bool:
        """Whether iteration k solves the guided problem with targets Z = W^{k-1}(tau)."""
        return False

    @property
    def guidance_rho(self) -> float:
        """The guidance weight of this method's guided solves (the evaluation's guided solves too)."""
        return self.gtl.rho

    def rho(self, k: int) -> float:
        """The weight iteration k's solves use: `guidance_rho` when guided, else 0 (the original NLP)."""
        return self.guidance_rho if self.guided(k) else 0.0

    def fresh_tasks(self, run, k: int):
        """N fresh tasks of iteration k (seeded by gtl.seed and k): what Regression and GTL-0 solve,
        full GTL's fixed set (k = 0) and the evaluation's equal-data control."""
        from orchestrator.sampling import sample_tasks
        from orchestrator.tasks import TaskSet

        return TaskSet(*sample_tasks(run.problem.task_space, self.gtl.n_tasks, self.gtl.seed, k))

    @abstractmethod
    def training_iterations(self, k: int) -> list[int]:
        """The iterations whose solutions W^k is fitted on."""

    def init_from(self, k: int) -> int | None:
        """The iteration whose network W^k starts from (None: from scratch)."""
        return None

    def should_stop(self, ctx, k: int) -> bool:
        """After iteration k: is the run finished? (default: after gtl.max_iterations iterations)"""
        return k + 1 >= self.gtl.max_iterations

    def label(self, k: int) -> str:
        """Name of W^k in evaluations and figures."""
        return "regression" if k == 0 else f"{self.name}_iter{k}"

    def validation_set(self, ctx):
        """(tau, X, T) that selects W^k instead of a hold-out of the training tasks, or None (the
        hold-out, `training.val_fraction`). Full GTL gives the validation tasks' original optima:
        every task of its fixed set is then fitted, none is a hold-out whose multipliers drift."""
        return None

    def summary(self, ctx, k: int) -> dict:
        """Method-specific numbers recorded with iteration k (e.g. multiplier change)."""
        return {}


class RunComplete(ConfigError):
    """The method said stop: no further iteration is run (not an error of the run)."""
