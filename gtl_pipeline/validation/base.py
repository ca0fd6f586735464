"""The validator interface: an independent numerical re-check of one problem's trajectories.

A problem's bundle names its validator (problems/<name>/validator.py); everything here works on
arrays and knows no problem, no storage and no orchestrator.
"""
from __future__ import annotations

from typing import Any, ClassVar, Mapping

from .report import Tolerances, ValidationReport


class Validator:
    """Re-checks trajectories of one problem. Subclasses set `tolerances_cls` and implement `check`.

    `config_tolerances` maps keys of the problem's config section to tolerance fields that take
    their value (e.g. a physical friction coefficient); other config keys are passed to `check` as
    `problem_config` (problem constants such as a cart mass).
    """

    tolerances_cls: ClassVar[type[Tolerances]]
    config_tolerances: ClassVar[dict[str, str]] = {}
    # Levels of feasibility besides 'executable' (every check at the strict tolerances): a level is a
    # subset of the checks, optionally with looser limits {check: limit}, e.g. 'dynamic': contact
    # wrench, limits and footprints within a stated distance, not the mm-level consistency checks.
    levels: ClassVar[dict[str, tuple[tuple[str, ...], dict[str, float]]]] = {}

    def tolerances(self, problem_config: Mapping | None = None, overrides: Any = None) -> Tolerances:
        """Defaults, then thresholds from the problem config, then `overrides` (an instance or a dict)."""
        cls = self.tolerances_cls
        if isinstance(overrides, cls):
            return overrides
        if overrides is not None and not isinstance(overrides, Mapping):
            raise TypeError(f"tolerances must be a {cls.__name__} or a dict, got {type(overrides).__name__}")
        from_cfg = {tol: float(problem_config[key]) for key, tol in self.config_tolerances.items()
                    if problem_config and key in problem_config}
        return cls.from_dict({**from_cfg, **dict(overrides or {})})

    def check(self, tau: Mapping[str, float], X, T, U=None, extras: Mapping | None = None, *,
              tol: Tolerances, problem_config: Mapping | None = None) -> ValidationReport:
        """One trajectory: tau by the task space's parameter names, X [L_T, p], T; U, extras optional."""
        raise NotImplementedError


def passes_level(report: ValidationReport, checks: tuple[str, ...], limits: dict[str, float] | None = None) -> bool:
    """Whether a report passes the given checks, each at the looser of its own limit and the level's
    (a level never is stricter than 'executable'); checks the report does not contain (not
    applicable, e.g. no U for a prediction) are skipped."""
    import math

    limits = limits or {}
    for name in checks:
        if name in report.violations:
            v = report.violations[name]
            if not (math.isfinite(v) and v <= max(limits.get(name, 0.0), report.limits[name])):
                return False
    return "finite" not in report.violations or report.passed
