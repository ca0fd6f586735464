"""Validation of stored shards and of predictions: finds the problem's validator through its bundle.

The validators themselves work on arrays (gtl_pipeline.validation, problems/<name>/validator.py);
this module does the reading: a shard's problem comes from its metadata, the problem constants from
the run's config when the shard lies in a run directory.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping

from gtl_pipeline.problems.registry import get_bundle
from gtl_pipeline.validation import validate_batch
from storage import RunDir, RunDirError, read_trajectory_shard
from storage.run_dir import verify_in_run


def validate_predictions(bundle, problem, tau, X, T, problem_config: Mapping | None = None) -> dict:
    """Feasibility of predictions (no U, no extras); `checked: False` when the problem has no validator."""
    validator = bundle.get_validator()
    if validator is None:
        return {"checked": False, "n": len(T), "n_passed": None, "pass_fraction": None, "failed_checks": {},
                "levels": {}}
    return {"checked": True, **validate_batch(validator, problem.task_space.names, tau, X, T,
                                              problem_config=problem_config)}


def find_run_config(path: str | os.PathLike) -> dict | None:
    """The `problem:` section of the run a shard belongs to (None outside a run directory)."""
    for parent in list(Path(path).resolve().parents)[:5]:
        rd = RunDir(parent)
        if rd.exists():
            try:
                section = rd.config().get("problem")
            except RunDirError:
                return None
            return dict(section) if isinstance(section, dict) else None
    return None


def validate_shard(path: str | os.PathLike, tolerances=None, problem_config: Mapping | None = None) -> dict:
    """Validate every trajectory of a trajectory shard (what `gtl validate PATH` runs per shard).

    Returns a JSON-serialisable dict: `path`, `problem`, `checked` (False when the problem has no
    validator), `n`, `n_passed`, `pass_fraction`, `pass_fraction_converged`, `by_outcome`,
    `failed_checks`, `worst`, `limits`, `tolerances` and `trajectories` (one entry per row).
    """
    verify_in_run(path)  # against the manifest of the run it lies in (page checksums: on read)
    meta, batch = read_trajectory_shard(path)
    if problem_config is None:
        problem_config = find_run_config(path)
    validator = get_bundle(meta.problem).get_validator()
    head = {"path": str(path), "problem": meta.problem, "param_names": list(meta.param_names)}
    if validator is None:
        return {**head, "checked": False, "n": len(batch), "n_passed": 0, "pass_fraction": None,
                "failed_checks": {}, "trajectories": []}
    res = validate_batch(validator, meta.param_names, batch.tau, batch.X, batch.T, batch.U, batch.extras,
                         tolerances=tolerances, problem_config=problem_config,
                         outcomes=[str(o) for o in batch.outcome], task_ids=batch.task_id)
    res["trajectories"] = res.pop("reports")
    return {**head, "checked": True, **res}
