"""A problem bundle: everything the pipeline needs of one problem, registered once.

Stages never switch on a problem's name: they ask its bundle for the problem (the NLP builder), its
validator (or none), the unit and channels of its error metric and its figures. Heavy parts are
named as "module:attribute" strings and imported on first use, so parsing a config (which looks a
bundle up) imports no solver, no Pinocchio model and no matplotlib.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from gtl_pipeline.registry import resolve


@dataclass(frozen=True)
class ErrorMetric:
    """The norm-inf metric of a problem: which states it runs over, in which unit.

    `channels` are state names; None means the generalised positions (the first half of the state).
    """

    unit: str = "rad"
    channels: tuple[str, ...] | None = None

    def indices(self, state_names: list[str]) -> list[int]:
        names = list(self.channels) if self.channels is not None else state_names[: len(state_names) // 2]
        missing = [n for n in names if n not in state_names]
        if missing:
            raise ValueError(f"error metric channels {missing} are not states ({state_names})")
        return [state_names.index(n) for n in names]


@dataclass(frozen=True, eq=False)
class ProblemBundle:
    """One registration per problem.

    problem:   "module:Class" of a `problems.base.Problem` subclass, built from the config's `problem:`
               section (the class checks its own options and names the field on error).
    validator: "module:attribute" of a `validation.Validator` instance, or None (the pipeline then
               reports feasibility as not checked instead of failing).
    metric:    the error metric's unit and channels.
    trajectory_figure: "module:function" f(X, T, tau: dict, U=None, extras=None) -> matplotlib Figure,
               or None (a generic per-state figure is drawn).
    smoke_options: problem options of a tiny instance, for the contract test and smoke runs.
    switch_parameter: a task parameter across whose sign the solution map is known to jump (None: no
               known switch); the piecewise baseline (gtl_pipeline/baselines.py) fits each side apart.
    """

    name: str
    problem: str | type
    validator: str | Any | None = None
    metric: ErrorMetric = ErrorMetric()
    trajectory_figure: str | Callable | None = None
    # Options of a tiny instance (few knots, few samples): what the contract test over every problem
    # and quick smoke runs use, so a new problem needs no test code of its own to be checked end to end.
    smoke_options: Mapping[str, Any] = field(default_factory=dict)
    switch_parameter: str | None = None
    # What `gtl report` draws: the states of its trajectory figure (None: the first two metric
    # channels) and the task parameter its continuity sweep varies (None: the first one).
    report_channels: tuple[str, ...] | None = None
    sweep_parameter: str | None = None
    # The (scheme, backend, evaluation) combinations this problem declares it works with, as problem-section
    # overrides over smoke_options; the contract test solves and validates a task with each. The smoke
    # options themselves (the default backend) are the first combination.
    solver_variants: tuple[Mapping[str, Any], ...] = ({},)
    doc: str = ""

    def problem_class(self) -> type:
        return resolve(self.problem)

    def make_problem(self, section: Mapping | None = None):
        return self.problem_class()(dict(section or {"name": self.name}))

    def get_validator(self):
        """The validator, or None when the problem has none."""
        return None if self.validator is None else resolve(self.validator)

    def error_indices(self, problem) -> list[int]:
        return self.metric.indices(list(problem.state_names))

    def switch_index(self, problem) -> int | None:
        """Index in tau of `switch_parameter` (None without one)."""
        if self.switch_parameter is None:
            return None
        names = list(problem.task_space.names)
        if self.switch_parameter not in names:
            raise ValueError(f"switch_parameter {self.switch_parameter!r} is not a task parameter ({names})")
        return names.index(self.switch_parameter)

    def error_channel_names(self, problem) -> list[str]:
        return [problem.state_names[i] for i in self.error_indices(problem)]

    def report_channel_names(self, problem) -> list[str]:
        names = list(self.report_channels) if self.report_channels else self.error_channel_names(problem)[:2]
        missing = [n for n in names if n not in problem.state_names]
        if missing:
            raise ValueError(f"{self.name}: report channels {missing} are not states")
        return names

    def figure(self, X: np.ndarray, T: float, tau: Mapping[str, float], U=None, extras=None, state_names=None):
        """The problem's figure of one trajectory (a generic state plot without one)."""
        if self.trajectory_figure is not None:
            return resolve(self.trajectory_figure)(X, T, tau, U=U, extras=extras)
        from gtl_pipeline.plotting.core import trajectory_figure

        return trajectory_figure(X, T, tau, state_names=state_names, title=self.name)
