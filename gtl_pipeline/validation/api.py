"""Dispatch by problem name, and whole-shard validation (what ``gtl validate PATH`` calls)."""
from __future__ import annotations

import math
import os
from collections import Counter
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .report import ValidationReport
from .swingup import SwingupTolerances, validate_swingup_trajectory
from .walking import ModelCache, WalkingTolerances, validate_walking_trajectory

PROBLEMS = ("swingup", "talos_walk")

# Keys of a problem's config section that set a validation threshold (config key -> tolerance field).
# Only the physical friction coefficient is taken over: the NLP's min_normal_force (50 N) and
# cop_margin (2 cm) are robustness margins; validation checks the physical limits (WalkingTolerances).
_WALK_CONFIG_TO_TOL = {"friction_mu": "friction_mu"}

_default_cache: ModelCache | None = None


def default_model_cache() -> ModelCache:
    """A process-wide cache of walking models (one Pinocchio model per morphology)."""
    global _default_cache
    if _default_cache is None:
        _default_cache = ModelCache()
    return _default_cache


def tolerances_for(problem_name: str, tolerances=None, problem_config: Mapping | None = None):
    """The tolerance dataclass of a problem: defaults, then thresholds from the problem config, then
    ``tolerances`` (a dataclass instance or a dict of overrides)."""
    if problem_name == "swingup":
        cls = SwingupTolerances
        from_cfg = {}
    elif problem_name == "talos_walk":
        cls = WalkingTolerances
        from_cfg = {tol: float(problem_config[key]) for key, tol in _WALK_CONFIG_TO_TOL.items()
                    if problem_config and key in problem_config}
    else:
        raise ValueError(f"no validator for problem {problem_name!r} (known: {', '.join(PROBLEMS)})")
    if isinstance(tolerances, cls):
        return tolerances
    if tolerances is not None and not isinstance(tolerances, Mapping):
        raise TypeError(f"tolerances must be a {cls.__name__} or a dict, got {type(tolerances).__name__}")
    return cls.from_dict({**from_cfg, **dict(tolerances or {})})


def validate_arrays(problem_name: str, param_names: Sequence[str], tau, X, T, U=None,
                    extras: Mapping | None = None, tolerances=None, problem_config: Mapping | None = None,
                    model_cache: ModelCache | None = None) -> ValidationReport:
    """Validate one trajectory given as arrays (tau [m] in ``param_names`` order, X [L_T, p], T).

    ``U`` and ``extras`` are optional (network predictions have neither). ``problem_config`` is the
    run's ``problem:`` config section (non-task constants: cart mass, bounds, friction, ...).
    """
    tau_arr = np.asarray(tau, dtype=float).ravel()
    names = list(param_names)
    if len(names) != tau_arr.size:
        raise ValueError(f"tau has {tau_arr.size} values for {len(names)} parameter names")
    tau_d = dict(zip(names, tau_arr.tolist()))
    tol = tolerances_for(problem_name, tolerances, problem_config)
    if problem_name == "swingup":
        return validate_swingup_trajectory(tau_d, X, T, U, constants=problem_config, tol=tol)
    cache = model_cache if model_cache is not None else default_model_cache()
    return validate_walking_trajectory(cache, tau_d, X, T, U, extras, tol=tol)


def validate_batch(problem_name: str, param_names: Sequence[str], tau, X, T, U=None, extras: Mapping | None = None,
                   tolerances=None, problem_config: Mapping | None = None,
                   model_cache: ModelCache | None = None) -> dict:
    """Validate n trajectories (e.g. network predictions: tau [n, m], X [n, L_T, p], T [n]).

    ``U`` [n, L_T, q] and ``extras`` {name: [n, L_T, k]} are optional. Returns the
    ``summarize_reports`` summary plus ``reports`` (one ``to_dict()`` per row); JSON-serialisable.
    """
    tau, X, T = np.atleast_2d(np.asarray(tau, float)), np.asarray(X, float), np.asarray(T, float).ravel()
    tol = tolerances_for(problem_name, tolerances, problem_config)
    reports = [validate_arrays(problem_name, param_names, tau[i], X[i], T[i], None if U is None else U[i],
                               {k: v[i] for k, v in (extras or {}).items()}, tolerances=tol,
                               problem_config=problem_config, model_cache=model_cache)
               for i in range(len(T))]
    return {**summarize_reports(reports), "tolerances": tol.to_dict(), "reports": [r.to_dict() for r in reports]}


def find_run_config(path: str | os.PathLike) -> dict | None:
    """The ``problem:`` section of the config.yaml of the run a shard belongs to (None if not found)."""
    import yaml

    p = Path(path).resolve()
    for parent in list(p.parents)[:4]:
        cfg = parent / "config.yaml"
        if cfg.is_file():
            try:
                data = yaml.safe_load(cfg.read_text()) or {}
            except Exception:
                return None
            section = data.get("problem") if isinstance(data, dict) else None
            return dict(section) if isinstance(section, dict) else None
    return None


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


def validate_shard(path: str | os.PathLike, tolerances=None, problem_config: Mapping | None = None,
                   model_cache: ModelCache | None = None) -> dict:
    """Validate every trajectory of a trajectory shard (Parquet, via ``storage``).

    Returns a JSON-serialisable dict: ``path``, ``problem``, ``n``, ``n_passed``, ``pass_fraction``,
    ``pass_fraction_converged`` (solved + acceptable rows), ``by_outcome``, ``failed_checks`` (check
    name -> number of rows failing it), ``worst`` (check -> largest value), ``limits``,
    ``tolerances`` (all thresholds used) and ``trajectories`` (one entry per row: ``task_id``,
    ``outcome``, ``passed``, ``failed``, ``violations``, ``limits``, ``details``).
    ``problem_config`` defaults to the ``problem:`` section of the run's config.yaml when the shard
    lies in a run directory.
    """
    from storage import read_trajectory_shard

    meta, batch = read_trajectory_shard(path)
    if problem_config is None:
        problem_config = find_run_config(path)
    tol = tolerances_for(meta.problem, tolerances, problem_config)
    cache = model_cache if model_cache is not None else default_model_cache()
    reports, rows = [], []
    for i in range(len(batch.task_id)):
        extras = {k: v[i] for k, v in (batch.extras or {}).items()}
        U = None if batch.U is None else batch.U[i]
        try:
            rep = validate_arrays(meta.problem, meta.param_names, batch.tau[i], batch.X[i], batch.T[i], U,
                                  extras, tolerances=tol, problem_config=problem_config, model_cache=cache)
        except (ValueError, np.linalg.LinAlgError) as exc:  # malformed row: a failed report, not a crash
            rep = ValidationReport(False, {"error": math.inf}, {"error": 0.0}, {})
            rep.details["error"] = math.nan
            rows_err = str(exc)
        else:
            rows_err = None
        reports.append(rep)
        row = {"task_id": int(batch.task_id[i]), "outcome": str(batch.outcome[i]), **rep.to_dict()}
        if rows_err:
            row["error"] = rows_err
        rows.append(row)
    out = {"path": str(path), "problem": meta.problem, "param_names": list(meta.param_names),
           **summarize_reports(reports, [str(o) for o in batch.outcome]),
           "tolerances": tol.to_dict(), "trajectories": rows}
    return out
