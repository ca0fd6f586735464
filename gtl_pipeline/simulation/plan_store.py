"""Planned walks on disk as data, not code: one .npz per walk (`numpy.load(allow_pickle=False)`).

The benchmarks keep every walk's planned steps so that another controller re-simulates the very same
plans (benchmarks/closed_loop.py --plans / --cache). A pickle would run whatever code a swapped file
holds when it is loaded; this format holds arrays and one JSON document only:

* ``meta``: a JSON string: ``{"format": FORMAT, "record": {...}, "steps": [{tau, T, source,
  converged, requested, fallback, transition, has_base_v0}, ...]}`` (the record's other fields:
  tasks, cpu_s, summary: JSON-able values);
* ``X_<k>``, ``U_<k>`` and, where the step has one, ``base_v0_<k>``: step k's arrays.

A file that is not one (another format, a truncated or swapped file) is one `PlanStoreError`.
"""
from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

import numpy as np

from storage.atomic import atomic_path

from .walk import PlannedStep

FORMAT = "gtl-planned-walk/1"


class PlanStoreError(ValueError):
    """A planned-walk file that cannot be read as one."""


def save_walk(path: str | os.PathLike, steps: list[PlannedStep], **record) -> Path:
    """Write `steps` and the JSON-able `record` fields (tasks, cpu_s, ...) atomically to `path`."""
    path = Path(path)
    arrays: dict[str, np.ndarray] = {}
    meta_steps = []
    for k, s in enumerate(steps):
        arrays[f"X_{k}"] = np.asarray(s.X, dtype=float)
        arrays[f"U_{k}"] = np.asarray(s.U, dtype=float)
        if s.base_v0 is not None:
            arrays[f"base_v0_{k}"] = np.asarray(s.base_v0, dtype=float)
        meta_steps.append({"tau": {n: float(v) for n, v in s.tau.items()}, "T": float(s.T), "source": str(s.source),
                           "converged": None if s.converged is None else bool(s.converged),
                           "requested": None if s.requested is None else {n: float(v) for n, v in s.requested.items()},
                           "fallback": str(s.fallback), "transition": bool(s.transition),
                           "has_base_v0": s.base_v0 is not None})
    meta = json.dumps({"format": FORMAT, "record": record, "steps": meta_steps})
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:  # the folder's temp file, renamed on success
        np.savez(fh, meta=np.array(meta), **arrays)
    return path


def load_walk(path: str | os.PathLike) -> dict:
    """{"steps": [PlannedStep, ...], **record} from a file of `save_walk`."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            if not isinstance(meta, dict) or meta.get("format") != FORMAT:
                raise PlanStoreError(f"{path}: not a planned walk of format {FORMAT}")
            steps = []
            for k, m in enumerate(meta["steps"]):
                steps.append(PlannedStep(
                    tau=m["tau"], X=z[f"X_{k}"], T=float(m["T"]), U=z[f"U_{k}"],
                    base_v0=z[f"base_v0_{k}"] if m["has_base_v0"] else None, source=m["source"],
                    converged=m["converged"], requested=m["requested"], fallback=m["fallback"],
                    transition=m["transition"]))
    except PlanStoreError:
        raise
    except (OSError, EOFError, ValueError, KeyError, TypeError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
        raise PlanStoreError(f"{path}: not a readable planned walk ({type(exc).__name__}: {exc})") from None
    return {**meta["record"], "steps": steps}
