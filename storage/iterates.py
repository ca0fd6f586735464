"""Solver iterates kept beside a trajectory shard (<shard>.iterate.npz): the primal vector w and the
multipliers lam_g, lam_x of every task's solve, one row per task (NaN rows where the solve failed).

Why: full GTL re-solves the same tasks every iteration with a slightly moved penalty; starting
Ipopt from the previous primal-dual point (acados-style stored iterates) instead of from the
network's prediction saves most of the interior-point iterations. An iterate is a warm-start hint,
never a result: a missing, unreadable or mis-sized file means "no hint" (read_iterates -> None),
and the solve it seeds is judged by Ipopt like any other.
"""
from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

from .atomic import atomic_path

SUFFIX = ".iterate.npz"


def iterate_path(parquet: str | os.PathLike) -> Path:
    """shard_00003.parquet -> shard_00003.iterate.npz (same folder)."""
    p = Path(parquet)
    return p.with_name(p.stem + SUFFIX)


def write_iterates(path: str | os.PathLike, task_id, w, lam_g, lam_x) -> Path:
    """Write the iterates atomically (arrays [n], [n, n_w], [n, n_g], [n, n_w])."""
    task_id = np.asarray(task_id, np.int64)
    arrays = {"w": np.asarray(w, np.float64), "lam_g": np.asarray(lam_g, np.float64),
              "lam_x": np.asarray(lam_x, np.float64)}
    for name, a in arrays.items():
        if a.ndim != 2 or a.shape[0] != task_id.shape[0]:
            raise ValueError(f"iterates.{name}: expected [{task_id.shape[0]}, n], got {a.shape}")
    if arrays["lam_x"].shape != arrays["w"].shape:
        raise ValueError(f"iterates.lam_x: shape {arrays['lam_x'].shape} != w's {arrays['w'].shape}")
    path = Path(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, task_id=task_id, **arrays)
    return path


def read_iterates(path: str | os.PathLike) -> dict[str, np.ndarray] | None:
    """The iterates of a shard, or None when the file is missing or unreadable (no hint)."""
    try:
        with np.load(Path(path), allow_pickle=False) as z:
            out = {k: np.asarray(z[k]) for k in ("task_id", "w", "lam_g", "lam_x")}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None
    n = out["task_id"].shape[0]
    if any(out[k].ndim != 2 or out[k].shape[0] != n for k in ("w", "lam_g", "lam_x")) \
            or out["lam_x"].shape != out["w"].shape:
        return None
    return out
