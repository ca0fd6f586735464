"""Parquet shards: the durable, query-able form of task and trajectory batches.

One row per task. Arrays are `fixed_shape_tensor` columns of float64 (the metric works at the
1e-3 rad level, float32 would eat into it); each task parameter also gets a plain `tau_<name>`
column so DuckDB / pandas users can filter without unpacking tensors. The ShardMeta travels as
JSON under schema metadata key b"gtl", so a shard is self-describing.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .atomic import atomic_path
from .batches import FORMAT_VERSION, SCALAR_COLUMNS, ShardMeta, TaskBatch, TrajectoryBatch
from .errors import ShardError

META_KEY = b"gtl"
KINDS = ("tasks", "trajectories")
_STRINGS = tuple(k for k, d in SCALAR_COLUMNS.items() if d is str)
_INTS = tuple(k for k, d in SCALAR_COLUMNS.items() if d is np.int64)
_FLOATS = tuple(k for k, d in SCALAR_COLUMNS.items() if d is np.float64)  # "T" first: written before X


def _tensor(arr: np.ndarray) -> pa.ExtensionArray:
    """[n, *shape] float64 -> fixed_shape_tensor column (built from storage: works for n == 0)."""
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    shape = [int(s) for s in arr.shape[1:]]
    storage = pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1), pa.float64()), int(np.prod(shape)))
    return pa.ExtensionArray.from_storage(pa.fixed_shape_tensor(pa.float64(), shape), storage)


def _common_columns(meta: ShardMeta, batch: TaskBatch | TrajectoryBatch) -> dict[str, pa.Array]:
    n = len(batch)
    cols: dict[str, pa.Array] = {
        "task_id": pa.array(batch.task_id, pa.int64()),
        "iteration": pa.array(np.full(n, batch.iteration, dtype=np.int64)),
        "tau": _tensor(batch.tau),
    }
    for j, name in enumerate(meta.param_names):
        cols[f"tau_{name}"] = pa.array(batch.tau[:, j], pa.float64())
    return cols


def _guide_columns(batch: TaskBatch | TrajectoryBatch) -> dict[str, pa.Array]:
    cols: dict[str, pa.Array] = {}
    for x, t in (("Z_X", "Z_T"), ("lam_X", "lam_T")):
        if getattr(batch, x) is not None:
            cols[x] = _tensor(getattr(batch, x))
            cols[t] = pa.array(getattr(batch, t), pa.float64())
    return cols


def _schema_metadata(meta: ShardMeta, kind: str) -> dict[bytes, bytes]:
    info = meta.to_dict()
    info["kind"] = kind
    return {META_KEY: json.dumps(info, sort_keys=True).encode()}


def _write(path: str | os.PathLike, table: pa.Table, row_group_size: int, overwrite: bool) -> Path:
    if int(row_group_size) < 1:
        raise ValueError(f"row_group_size: must be >= 1, got {row_group_size}")
    with atomic_path(path, overwrite=overwrite) as tmp:
        # page checksums (CRC32 of every data page) let a reader catch a flipped byte by itself
        pq.write_table(table, tmp, row_group_size=int(row_group_size), compression="zstd", write_page_checksum=True)
    return Path(path)


def trajectory_table(meta: ShardMeta, batch: TrajectoryBatch) -> pa.Table:
    """The Arrow table written for a trajectory batch (checked against meta)."""
    batch.validate(meta)
    cols = _common_columns(meta, batch)
    cols["T"] = pa.array(batch.T, pa.float64())
    cols["X"] = _tensor(batch.X)
    cols["U"] = _tensor(batch.U)
    for name in _STRINGS:
        cols[name] = pa.array(getattr(batch, name).tolist(), pa.string())
    cols["iterations"] = pa.array(batch.iterations, pa.int64())
    for name in _FLOATS[1:]:
        cols[name] = pa.array(getattr(batch, name), pa.float64())
    cols.update(_guide_columns(batch))
    for name in meta.extra_names:
        cols[f"extra_{name}"] = _tensor(batch.extras[name])
    for name in meta.scalar_names:
        cols[f"scalar_{name}"] = pa.array(batch.scalars[name], pa.float64())
    return pa.table(cols).replace_schema_metadata(_schema_metadata(meta, "trajectories"))


def task_table(meta: ShardMeta, batch: TaskBatch) -> pa.Table:
    """The Arrow table written for a task batch (checked against meta)."""
    batch.validate(meta)
    cols = _common_columns(meta, batch)
    cols.update(_guide_columns(batch))
    for name in TaskBatch.WARM:
        if getattr(batch, name) is not None:
            cols[name] = _tensor(getattr(batch, name))
    return pa.table(cols).replace_schema_metadata(_schema_metadata(meta, "tasks"))


def write_trajectory_shard(path: str | os.PathLike, meta: ShardMeta, batch: TrajectoryBatch,
                           row_group_size: int = 256, *, overwrite: bool = False) -> Path:
    """Write a trajectory shard atomically; an existing different file raises OverwriteError."""
    return _write(path, trajectory_table(meta, batch), row_group_size, overwrite)


def write_task_shard(path: str | os.PathLike, meta: ShardMeta, batch: TaskBatch,
                     row_group_size: int = 256, *, overwrite: bool = False) -> Path:
    """Write a task shard atomically (rho, gamma travel in the metadata)."""
    return _write(path, task_table(meta, batch), row_group_size, overwrite)


# ---------------------------------------------------------------- reading

def _fail(path: Any, exc: BaseException) -> ShardError:
    if isinstance(exc, ShardError):
        return exc
    if isinstance(exc, FileNotFoundError):
        return ShardError(path, "no such file")
    return ShardError(path, f"unreadable ({type(exc).__name__}: {exc})")


_READ_ERRORS = (pa.ArrowException, OSError, ValueError, KeyError, TypeError)


def _open(path: Any) -> pq.ParquetFile:
    """A Parquet file whose page checksums are verified as its pages are read."""
    return pq.ParquetFile(path, page_checksum_verification=True)


def _meta_from_schema(path: Any, schema: pa.Schema, kind: str | None) -> tuple[ShardMeta, str]:
    raw = schema.metadata or {}
    if META_KEY not in raw:
        raise ShardError(path, "Parquet file without gtl metadata: not a gtl shard")
    info = json.loads(raw[META_KEY])
    version = info.get("format_version")
    if version != FORMAT_VERSION:
        raise ShardError(path, f"format_version {version}, this code reads {FORMAT_VERSION}")
    found = info.get("kind")
    if found not in KINDS:
        raise ShardError(path, f"unknown shard kind {found!r}")
    if kind is not None and found != kind:
        raise ShardError(path, f"is a {found} shard, expected {kind}")
    return ShardMeta.from_dict(info), found


def read_shard_info(path: str | os.PathLike) -> dict[str, Any]:
    """Footer-only look at a shard: meta, kind, rows, row groups, Arrow schema (no data read)."""
    try:
        pf = _open(path)
        meta, kind = _meta_from_schema(path, pf.schema_arrow, None)
        return {"meta": meta, "kind": kind, "rows": pf.metadata.num_rows,
                "row_groups": pf.metadata.num_row_groups, "schema": pf.schema_arrow}
    except _READ_ERRORS as exc:
        raise _fail(path, exc) from exc


def read_shard_columns(path: str | os.PathLike, columns: list[str]) -> tuple[ShardMeta, str, pa.Table]:
    """Read only some columns (e.g. scalars for a summary) with the same error handling."""
    try:
        pf = _open(path)
        meta, kind = _meta_from_schema(path, pf.schema_arrow, None)
        names = set(pf.schema_arrow.names)
        return meta, kind, pf.read(columns=[c for c in columns if c in names])
    except _READ_ERRORS as exc:
        raise _fail(path, exc) from exc


def _read(path: Any, kind: str) -> tuple[ShardMeta, pa.Table]:
    try:
        pf = _open(path)
        meta, _ = _meta_from_schema(path, pf.schema_arrow, kind)
        return meta, pf.read()
    except _READ_ERRORS as exc:
        raise _fail(path, exc) from exc


def _column(path: Any, table: pa.Table, name: str) -> pa.ChunkedArray:
    if name not in table.column_names:
        raise ShardError(path, f"missing column {name!r}")
    col = table.column(name)
    if col.null_count:
        raise ShardError(path, f"column {name!r} has {col.null_count} nulls")
    return col


def _tensor_np(path: Any, table: pa.Table, name: str, shape: tuple[int, ...]) -> np.ndarray:
    parts = []
    for chunk in _column(path, table, name).chunks:
        storage = chunk.storage if isinstance(chunk, pa.ExtensionArray) else chunk
        if not pa.types.is_fixed_size_list(storage.type):
            raise ShardError(path, f"column {name!r} is {chunk.type}, expected a fixed-shape tensor")
        parts.append(storage.flatten().to_numpy(zero_copy_only=False))
    flat = np.concatenate(parts) if parts else np.zeros(0)
    try:
        return flat.astype(np.float64, copy=False).reshape((table.num_rows, *shape))
    except ValueError:
        raise ShardError(path, f"column {name!r} holds {flat.size} values, expected shape {(table.num_rows, *shape)}") from None


def _np(path: Any, table: pa.Table, name: str) -> np.ndarray:
    return _column(path, table, name).to_numpy()


def _guides(path: Any, meta: ShardMeta, table: pa.Table) -> dict[str, np.ndarray | None]:
    out: dict[str, np.ndarray | None] = {}
    for x, t in (("Z_X", "Z_T"), ("lam_X", "lam_T")):
        present = x in table.column_names
        out[x] = _tensor_np(path, table, x, (meta.L_T, meta.p)) if present else None
        out[t] = _np(path, table, t) if present else None
    return out


def _check_iteration(path: Any, meta: ShardMeta, table: pa.Table) -> None:
    it = _np(path, table, "iteration")
    if it.size and not np.all(it == meta.iteration):
        raise ShardError(path, f"iteration column {sorted(set(it.tolist()))} disagrees with metadata {meta.iteration}")


def read_trajectory_shard(path: str | os.PathLike) -> tuple[ShardMeta, TrajectoryBatch]:
    """Read a whole trajectory shard; anything unreadable or inconsistent raises ShardError."""
    meta, table = _read(path, "trajectories")
    try:
        _check_iteration(path, meta, table)
        L = meta.L_T
        batch = TrajectoryBatch(
            task_id=_np(path, table, "task_id"), iteration=meta.iteration,
            tau=_tensor_np(path, table, "tau", (meta.m,)),
            X=_tensor_np(path, table, "X", (L, meta.p)), U=_tensor_np(path, table, "U", (L, meta.q)),
            **{k: _np(path, table, k) for k in (*_FLOATS, *_INTS)},
            **{k: np.asarray(_column(path, table, k).to_pylist(), dtype=str) for k in _STRINGS},
            **_guides(path, meta, table),
            extras={k: _tensor_np(path, table, f"extra_{k}", (L, len(v))) for k, v in meta.extra_names.items()},
            scalars={k: _np(path, table, f"scalar_{k}") for k in meta.scalar_names},
        )
        return meta, batch.validate(meta)
    except (ValueError, pa.ArrowException) as exc:
        raise _fail(path, exc) from exc


def read_task_shard(path: str | os.PathLike) -> tuple[ShardMeta, TaskBatch]:
    """Read a task shard; anything unreadable or inconsistent raises ShardError."""
    meta, table = _read(path, "tasks")
    try:
        _check_iteration(path, meta, table)
        warm = {}
        for name in TaskBatch.WARM:
            if name in table.column_names:
                width = table.schema.field(name).type.shape if hasattr(table.schema.field(name).type, "shape") else None
                if not width or len(width) != 1:
                    raise ShardError(path, f"column {name!r} is {table.schema.field(name).type}, expected a 1-D tensor per row")
                warm[name] = _tensor_np(path, table, name, (int(width[0]),))
        batch = TaskBatch(task_id=_np(path, table, "task_id"), iteration=meta.iteration,
                          tau=_tensor_np(path, table, "tau", (meta.m,)), **_guides(path, meta, table), **warm)
        return meta, batch.validate(meta)
    except (ValueError, pa.ArrowException) as exc:
        raise _fail(path, exc) from exc
