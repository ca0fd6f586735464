"""Validation of one trajectory or a batch, given a problem's validator (see base.Validator)."""
from __future__ import annotations

import math
from collections import Counter
from typing import Any, Mapping, Sequence

import numpy as np

from .base import Validator, passes_level
from .report import ValidationReport


def validate_arrays(validator: Validator, param_names: Sequence[str], tau, X, T, U=None,
                    extras: Mapping | None = None, tolerances=None,
                    problem_config: Mapping | None = None) -> ValidationReport:
    """Validate one trajectory given as arrays (tau [m] in `param_names` order, X [L_T, p], T).

    `U` and `extras` are optional (network predictions have neither). `problem_config` is the run's
    `problem:` config section (non-task constants: cart mass, bounds, friction, ...).
    """
    tau_arr = np.asarray(tau, dtype=float).ravel()
    names = list(param_names)
    if len(names) != tau_arr.size:
        raise ValueError(f"tau has {tau_arr.size} values for {len(names)} parameter names")
    tol = validator.tolerances(problem_config, tolerances)
    return validator.check(dict(zip(names, tau_arr.tolist())), X, T, U, extras, tol=tol,
                           problem_config=problem_config)


def validate_batch(validator: Validator, param_names: Sequence[str], tau, X, T, U=None,
                   extras: Mapping | None = None, tolerances=None, problem_config: Mapping | None = None,
                   outcomes: Sequence[str] | None = None, task_ids: Sequence[int] | None = None) -> dict:
    """Validate n trajectories (e.g. network predictions: tau [n, m], X [n, L_T, p], T [n]).

    `U` [n, L_T, q] and `extras` {name: [n, L_T, k]} are optional. A malformed row becomes a failed
    report (check 'error'), not a crash. Returns the `summarize_reports` summary plus `tolerances` and
    `reports` (one dict per row, with `task_id` and `outcome` when given); JSON-serialisable.
    """
    tau, X, T = np.atleast_2d(np.asarray(tau, float)), np.asarray(X, float), np.asarray(T, float).ravel()
    tol = validator.tolerances(problem_config, tolerances)
    reports, rows = [], []
    for i in range(len(T)):
        row: dict[str, Any] = {}
        try:
            rep = validate_arrays(validator, param_names, tau[i], X[i], T[i], None if U is None else U[i],
                                  {k: v[i] for k, v in (extras or {}).items()}, tolerances=tol,
                                  problem_config=problem_config)
        except (ValueError, np.linalg.LinAlgError) as exc:
            rep = ValidationReport(False, {"error": math.inf}, {"error": 0.0}, {})
            row["error"] = str(exc)
        reports.append(rep)
        if task_ids is not None:
            row["task_id"] = int(task_ids[i])
        if outcomes is not None:
            row["outcome"] = str(outcomes[i])
        rows.append({**row, **rep.to_dict()})
    levels = {"executable": (sum(r.passed for r in reports) / len(reports)) if reports else None}
    for level, (checks, limits) in validator.levels.items():
        ok = [passes_level(r, checks, limits) for r in reports]
        levels[level] = (sum(ok) / len(ok)) if ok else None
        for row, passed in zip(rows, ok):
            row.setdefault("levels", {})[level] = bool(passed)
    return {**summarize_reports(reports, None if outcomes is None else [str(o) for o in outcomes]),
            "levels": levels, "tolerances": tol.to_dict(), "reports": rows}


def _finite_or_none(x: float):
    return x if math.isfinite(x) else None


def summarize_reports(reports: Sequence[ValidationReport], outcomes: Sequence[str] | None = None) -> dict:
    """Pass fractions (overall and per solver outcome), failure counts and worst value per check."""
    n = len(reports)
    n_pass = sum(r.passed for r in reports)
    failed = Counter(name for r in reports for name in r.failed_checks)
    worst: dict[str, float] = {}
    limits: dict[str, float] = {}
    for r in reports:
        for k, v in r.violations.items():
            v = v if math.isfinite(v) else math.inf
            worst[k] = max(worst.get(k, -math.inf), v)
            limits.setdefault(k, r.limits[k])
    out: dict[str, Any] = {"n": n, "n_passed": int(n_pass), "pass_fraction": (n_pass / n) if n else None,
                           "failed_checks": dict(failed.most_common()),
                           "worst": {k: _finite_or_none(v) for k, v in worst.items()}, "limits": limits}
    if outcomes is not None:
        by: dict[str, dict] = {}
        for o in sorted(set(outcomes)):
            idx = [i for i, oo in enumerate(outcomes) if oo == o]
            k = sum(reports[i].passed for i in idx)
            by[o] = {"n": len(idx), "n_passed": int(k), "pass_fraction": k / len(idx)}
        out["by_outcome"] = by
        conv = [i for i, o in enumerate(outcomes) if o in ("solved", "acceptable")]
        out["pass_fraction_converged"] = (sum(reports[i].passed for i in conv) / len(conv)) if conv else None
    return out
