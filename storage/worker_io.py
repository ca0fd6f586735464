"""What a worker checks before it solves a task shard, and how it writes its outputs.

`validate_task_batch` refuses a task shard that cannot be solved as asked (a NaN, an infinity or an
out-of-range tau, duplicate or negative task ids, non-finite targets or multipliers) with one line,
before any solver time is spent or any output is written. `write_trajectory_outputs` writes the
trajectory shard and its MCAP side file as a pair: both are complete in temporary files first, the
MCAP is published, then the Parquet shard, which is what makes the pair count as written (readers
and the manifest look at the Parquet shard); a failure leaves neither.
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from .atomic import atomic_path
from .batches import ShardMeta, TaskBatch, TrajectoryBatch
from .errors import ShardError


def _first_bad(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def validate_task_batch(meta: ShardMeta, batch: TaskBatch, low: Any, high: Any,
                        path: str | os.PathLike = "<task shard>") -> TaskBatch:
    """Check a task shard before solving it; ShardError (naming the shard, the task and the value) if
    it cannot be solved as given. `low`, `high`: the problem's task ranges ([m] each)."""
    names = list(meta.param_names)
    tau = np.asarray(batch.tau, dtype=float)
    ids = np.asarray(batch.task_id)
    low, high = np.asarray(low, dtype=float).reshape(-1), np.asarray(high, dtype=float).reshape(-1)
    if tau.ndim != 2 or tau.shape[1] != len(names) or low.shape != (len(names),) or high.shape != (len(names),):
        raise ShardError(path, f"tau has shape {tau.shape}, expected [n, {len(names)}] ({names})")
    if len(ids) != len(tau):
        raise ShardError(path, f"{len(ids)} task ids for {len(tau)} tasks")
    if ids.size and (ids < 0).any():
        raise ShardError(path, f"task id {int(ids[_first_bad(ids < 0)])} is negative")
    uniq, counts = np.unique(ids, return_counts=True)
    if (counts > 1).any():
        dup = uniq[counts > 1]
        raise ShardError(path, f"task id {int(dup[0])} appears {int(counts[counts > 1][0])} times "
                               f"({len(dup)} duplicated id(s)): each task must be solved once")
    for label, v in (("rho", meta.rho), ("gamma", meta.gamma)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ShardError(path, f"metadata {label} = {str(v)[:40]} must be a finite number >= 0")
    bad = ~np.isfinite(tau)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise ShardError(path, f"task {int(ids[r])}: {names[c]} = {tau[r, c]} is not a finite number")
    outside = (tau < low) | (tau > high)
    if outside.any():
        r, c = np.argwhere(outside)[0]
        raise ShardError(path, f"task {int(ids[r])}: {names[c]} = {tau[r, c]:g} is outside the problem's range "
                               f"[{low[c]:g}, {high[c]:g}]")
    for name in ("Z_X", "Z_T", "lam_X", "lam_T"):
        arr = getattr(batch, name, None)
        if arr is not None:
            arr = np.asarray(arr, dtype=float)
            fin = np.isfinite(arr.reshape(len(arr), -1)).all(axis=1)
            if not fin.all():
                raise ShardError(path, f"task {int(ids[_first_bad(~fin)])}: {name} holds a value that is not finite")
    if getattr(batch, "Z_T", None) is not None and (np.asarray(batch.Z_T) <= 0).any():
        bad_t = np.asarray(batch.Z_T) <= 0
        raise ShardError(path, f"task {int(ids[_first_bad(bad_t)])}: Z_T = {float(np.asarray(batch.Z_T)[bad_t][0]):g} "
                               "must be a positive duration")
    return batch


def write_trajectory_outputs(out: str | os.PathLike, meta: ShardMeta, batch: TrajectoryBatch,
                             write_mcap: bool = True) -> Path:
    """Write `out` (.parquet) and, with `write_mcap`, its .mcap side file, atomically as a pair."""
    from .mcap_shards import write_mcap_shard
    from .parquet_shards import write_trajectory_shard

    out = Path(out)
    mcap = out.with_suffix(".mcap")
    batch.validate(meta)
    if len(set(np.asarray(batch.task_id).tolist())) != len(batch):
        raise ShardError(out, "duplicate task ids in the solved batch: nothing written")
    published_mcap = False
    try:
        with atomic_path(out, overwrite=False) as tmp_parquet:
            write_trajectory_shard(tmp_parquet, meta, batch, overwrite=True)
            if write_mcap:
                with atomic_path(mcap, overwrite=True) as tmp_mcap:
                    write_mcap_shard(tmp_mcap, meta, batch, overwrite=True)
                published_mcap = True
        return out  # the Parquet shard, published last, commits the pair
    except BaseException:
        if published_mcap:  # the Parquet shard did not land: its side file must not stay alone
            try:
                mcap.unlink()
            except FileNotFoundError:
                pass
        raise
