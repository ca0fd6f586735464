"""In-memory shard contents: column-wise numpy batches plus the metadata that gives them meaning.

Workers produce one small dict per task (`TrajectoryBatch.from_rows`); everything downstream
(training, metrics, inspect) works on whole columns, so the batch is stored column-wise.
Shapes are checked against `ShardMeta` so a bad shard fails at write time, naming the field.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

FORMAT_VERSION = 1
# infeasible: every start of a multi-start ended in the solver's local infeasibility (the task is kept,
# X NaN; problems/multistart.py). Readers that want usable optima take CONVERGED, not "!= 'failed'".
OUTCOMES = ("solved", "acceptable", "failed", "infeasible")
CONVERGED = ("solved", "acceptable")
# warm_iterate: from a stored primal-dual iterate; repair: the original NLP from Z on a bounded budget
STARTS = ("cold", "warm", "cold_fallback", "warm_iterate", "repair")


@dataclass
class ShardMeta:
    """What a shard's columns mean: problem, named task parameters, states, controls, extras.

    `position_names` (optional) lists the states that are joint positions (MCAP export);
    without it the first p//2 states are positions and the rest their velocities.
    """

    problem: str
    param_names: list[str]
    param_units: list[str]
    state_names: list[str]
    control_names: list[str]
    L_T: int
    iteration: int
    extra_names: dict[str, list[str]] = field(default_factory=dict)
    scalar_names: list[str] = field(default_factory=list)  # per-trajectory scalars (columns scalar_<name>)
    rho: float = 0.0
    gamma: float = 1.0
    format_version: int = FORMAT_VERSION
    position_names: list[str] | None = None
    keep_iterates: bool = False  # task shards: the worker writes its solves' iterates (storage/iterates.py)
    # task shards (evaluation): solve the ORIGINAL NLP once from each task's Z instead of the start ladder;
    # K > 0: at most K iterations (a repair of a prediction, start 'repair'), -1: the solver's own budget
    # (start 'warm', no cold retry); 0: the ladder. Shards written before this field read as 0.
    repair_iterations: int = 0

    def __post_init__(self) -> None:
        self.param_names = [str(s) for s in self.param_names]
        self.param_units = [str(s) for s in self.param_units]
        self.state_names = [str(s) for s in self.state_names]
        self.control_names = [str(s) for s in self.control_names]
        self.extra_names = {str(k): [str(s) for s in v] for k, v in dict(self.extra_names).items()}
        self.scalar_names = [str(s) for s in self.scalar_names]
        if len(set(self.scalar_names)) != len(self.scalar_names) or any(not s for s in self.scalar_names):
            raise ValueError(f"ShardMeta.scalar_names: names must be non-empty and unique, got {self.scalar_names}")
        self.L_T, self.iteration, self.format_version = int(self.L_T), int(self.iteration), int(self.format_version)
        self.rho, self.gamma = float(self.rho), float(self.gamma)
        self.keep_iterates = bool(self.keep_iterates)
        if isinstance(self.repair_iterations, bool) or int(self.repair_iterations) != self.repair_iterations \
                or int(self.repair_iterations) < -1:
            raise ValueError(f"ShardMeta.repair_iterations: must be an integer >= -1, got {self.repair_iterations!r}")
        self.repair_iterations = int(self.repair_iterations)
        if len(self.param_units) != len(self.param_names):
            raise ValueError(f"ShardMeta.param_units: {len(self.param_units)} units for {len(self.param_names)} parameters")
        for name in ("param_names", "state_names", "control_names"):
            values = getattr(self, name)
            if len(set(values)) != len(values) or any(not v for v in values):
                raise ValueError(f"ShardMeta.{name}: names must be non-empty and unique, got {values}")
        if self.L_T < 2:
            raise ValueError(f"ShardMeta.L_T: need at least 2 samples, got {self.L_T}")
        if self.iteration < 0:
            raise ValueError(f"ShardMeta.iteration: must be >= 0, got {self.iteration}")
        for k, v in self.extra_names.items():
            if not k or not v:
                raise ValueError(f"ShardMeta.extra_names: extra {k!r} needs a name and at least one column name")
        if self.position_names is not None:
            self.position_names = [str(s) for s in self.position_names]
            unknown = [s for s in self.position_names if s not in self.state_names]
            if unknown:
                raise ValueError(f"ShardMeta.position_names: {unknown} are not state names")

    @property
    def p(self) -> int:
        return len(self.state_names)

    @property
    def q(self) -> int:
        return len(self.control_names)

    @property
    def m(self) -> int:
        return len(self.param_names)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (with the derived p, q, m for readers that do not use this class)."""
        d = dataclasses.asdict(self)
        d.update(p=self.p, q=self.q, m=self.m)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ShardMeta":
        """Inverse of to_dict; unknown keys are ignored, derived p/q/m are checked."""
        names = {f.name for f in dataclasses.fields(cls)}
        meta = cls(**{k: v for k, v in d.items() if k in names})
        for key in ("p", "q", "m"):
            if key in d and int(d[key]) != getattr(meta, key):
                raise ValueError(f"ShardMeta.{key}: stored {d[key]} but names give {getattr(meta, key)}")
        return meta


def _as(name: str, owner: str, value: Any, dtype: Any, ndim: int) -> np.ndarray:
    arr = np.asarray(value, dtype=dtype)
    if arr.ndim != ndim:
        raise ValueError(f"{owner}.{name}: expected {ndim} dimensions, got shape {arr.shape}")
    return arr


def _check_shape(owner: str, name: str, arr: np.ndarray | None, shape: tuple[int, ...]) -> None:
    if arr is not None and arr.shape != shape:
        raise ValueError(f"{owner}.{name}: expected shape {shape}, got {arr.shape}")


class _Batch:
    """Row-wise operations shared by the batch types (per-row arrays along axis 0)."""

    _SPEC: ClassVar[dict[str, tuple[Any, int]]]  # per-row field -> (dtype, ndim)
    _OPTIONAL_PAIRS: ClassVar[tuple[tuple[str, str], ...]] = (("Z_X", "Z_T"), ("lam_X", "lam_T"))

    def _coerce(self) -> None:
        owner = type(self).__name__
        self.iteration = int(self.iteration)
        for name, (dtype, ndim) in self._SPEC.items():
            value = getattr(self, name)
            if value is not None:
                setattr(self, name, _as(name, owner, value, dtype, ndim))
        n = len(self.task_id)
        for name in self._SPEC:
            value = getattr(self, name)
            if value is not None and value.shape[0] != n:
                raise ValueError(f"{owner}.{name}: {value.shape[0]} rows, task_id has {n}")
        for a, b in self._OPTIONAL_PAIRS:
            if (getattr(self, a) is None) != (getattr(self, b) is None):
                raise ValueError(f"{owner}.{a}/{b}: give both or neither")
        if self.lam_X is not None and self.Z_X is None:
            raise ValueError(f"{owner}.lam_X: multipliers need the targets Z_X/Z_T")

    def _check_common(self, meta: ShardMeta) -> None:
        owner = type(self).__name__
        n, L, p = len(self), meta.L_T, meta.p
        if self.iteration != meta.iteration:
            raise ValueError(f"{owner}.iteration: batch has {self.iteration}, meta has {meta.iteration}")
        _check_shape(owner, "tau", self.tau, (n, meta.m))
        for name in ("Z_X", "lam_X"):
            _check_shape(owner, name, getattr(self, name), (n, L, p))

    def __len__(self) -> int:
        return int(self.task_id.shape[0])

    def _per_row(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self._SPEC}

    def select(self, mask_or_indices: Any):
        """Rows picked by a boolean mask or integer indices (a new batch, arrays copied)."""
        idx = np.asarray(mask_or_indices)
        if idx.dtype == bool and idx.shape != (len(self),):
            raise ValueError(f"{type(self).__name__}.select: mask of shape {idx.shape} for {len(self)} rows")
        if idx.dtype != bool:
            idx = idx.astype(np.int64)
        kwargs = {k: (None if v is None else v[idx]) for k, v in self._per_row().items()}
        return self._rebuild(kwargs, lambda arr: arr[idx])

    @classmethod
    def concat(cls, batches: Sequence[Any]):
        """Stack batches of one iteration with the same optional fields (and extras)."""
        batches = list(batches)
        if not batches:
            raise ValueError(f"{cls.__name__}.concat: no batches")
        first = batches[0]
        for b in batches[1:]:
            if b.iteration != first.iteration:
                raise ValueError(f"{cls.__name__}.iteration: cannot concat iterations {first.iteration} and {b.iteration}")
            for name, v in b._per_row().items():
                if (v is None) != (getattr(first, name) is None):
                    raise ValueError(f"{cls.__name__}.{name}: present in some batches only")
        kwargs = {
            name: (None if v is None else np.concatenate([getattr(b, name) for b in batches]))
            for name, v in first._per_row().items()
        }
        return first._rebuild(kwargs, None, batches)

    def _rebuild(self, kwargs, index_fn, batches=None):
        return type(self)(iteration=self.iteration, **kwargs)


@dataclass(eq=False)
class TaskBatch(_Batch):
    """A worker's input: the tasks tau and, for guided iterations, the targets Z and multipliers.

    `warm_w`, `warm_lam_g`, `warm_lam_x` (optional, all or none, [n, n_w] / [n, n_g] / [n, n_w]): a
    previous primal-dual iterate per task to start the solve from (full GTL); a row with NaN has none."""

    task_id: np.ndarray
    iteration: int
    tau: np.ndarray
    Z_X: np.ndarray | None = None
    Z_T: np.ndarray | None = None
    lam_X: np.ndarray | None = None
    lam_T: np.ndarray | None = None
    warm_w: np.ndarray | None = None
    warm_lam_g: np.ndarray | None = None
    warm_lam_x: np.ndarray | None = None

    _SPEC: ClassVar = {
        "task_id": (np.int64, 1), "tau": (np.float64, 2),
        "Z_X": (np.float64, 3), "Z_T": (np.float64, 1), "lam_X": (np.float64, 3), "lam_T": (np.float64, 1),
        "warm_w": (np.float64, 2), "warm_lam_g": (np.float64, 2), "warm_lam_x": (np.float64, 2),
    }
    WARM: ClassVar[tuple[str, ...]] = ("warm_w", "warm_lam_g", "warm_lam_x")

    def __post_init__(self) -> None:
        self._coerce()
        given = [getattr(self, k) is not None for k in self.WARM]
        if any(given) and not all(given):
            raise ValueError(f"TaskBatch.{'/'.join(self.WARM)}: give all or none")
        if all(given) and self.warm_lam_x.shape != self.warm_w.shape:
            raise ValueError(f"TaskBatch.warm_lam_x: shape {self.warm_lam_x.shape} != warm_w's {self.warm_w.shape}")

    def validate(self, meta: ShardMeta) -> "TaskBatch":
        """Raise ValueError naming the field whose shape disagrees with meta."""
        self._check_common(meta)
        return self


# The per-trajectory scalar columns of a trajectory shard, in storage order, with their numpy dtype:
# the one list that batches, Parquet shards and summaries derive theirs from.
SCALAR_COLUMNS: dict[str, Any] = {
    "T": np.float64, "status": str, "outcome": str, "start": str, "iterations": np.int64,
    "solve_time_s": np.float64, "wall_time_s": np.float64, "cost": np.float64, "guide_distance": np.float64,
}
_ROW_SCALARS = tuple(SCALAR_COLUMNS)
_ROW_REQUIRED = ("task_id", "tau", "X", "U") + _ROW_SCALARS
_ROW_OPTIONAL = ("Z_X", "Z_T", "lam_X", "lam_T")


@dataclass(eq=False)
class TrajectoryBatch(_Batch):
    """Solved trajectories of one iteration, with solver diagnostics, one row per task."""

    task_id: np.ndarray
    iteration: int
    tau: np.ndarray
    T: np.ndarray
    X: np.ndarray
    U: np.ndarray
    status: np.ndarray
    outcome: np.ndarray
    start: np.ndarray
    iterations: np.ndarray
    solve_time_s: np.ndarray
    wall_time_s: np.ndarray
    cost: np.ndarray
    guide_distance: np.ndarray
    Z_X: np.ndarray | None = None
    Z_T: np.ndarray | None = None
    lam_X: np.ndarray | None = None
    lam_T: np.ndarray | None = None
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    scalars: dict[str, np.ndarray] = field(default_factory=dict)  # name -> [n]

    _SPEC: ClassVar = {
        "task_id": (np.int64, 1), "tau": (np.float64, 2), "X": (np.float64, 3), "U": (np.float64, 3),
        **{name: (dtype, 1) for name, dtype in SCALAR_COLUMNS.items()},
        "Z_X": (np.float64, 3), "Z_T": (np.float64, 1), "lam_X": (np.float64, 3), "lam_T": (np.float64, 1),
    }

    def __post_init__(self) -> None:
        self._coerce()
        n = len(self)
        self.extras = {str(k): _as(f"extras[{k!r}]", "TrajectoryBatch", v, np.float64, 3) for k, v in dict(self.extras).items()}
        self.scalars = {str(k): _as(f"scalars[{k!r}]", "TrajectoryBatch", v, np.float64, 1)
                        for k, v in dict(self.scalars).items()}
        for k, v in self.scalars.items():
            if v.shape[0] != n:
                raise ValueError(f"TrajectoryBatch.scalars[{k!r}]: {v.shape[0]} rows, task_id has {n}")
        for k, v in self.extras.items():
            if v.shape[0] != n:
                raise ValueError(f"TrajectoryBatch.extras[{k!r}]: {v.shape[0]} rows, task_id has {n}")
        for name, allowed in (("outcome", OUTCOMES), ("start", STARTS)):
            bad = sorted(set(getattr(self, name).tolist()) - set(allowed))
            if bad:
                raise ValueError(f"TrajectoryBatch.{name}: unknown values {bad}, expected one of {allowed}")

    @property
    def converged(self) -> np.ndarray:
        """Rows whose solve converged (outcome in CONVERGED): neither 'failed' nor 'infeasible'."""
        return np.isin(self.outcome, CONVERGED)

    def validate(self, meta: ShardMeta) -> "TrajectoryBatch":
        """Raise ValueError naming the field whose shape disagrees with meta."""
        self._check_common(meta)
        n, L = len(self), meta.L_T
        _check_shape("TrajectoryBatch", "X", self.X, (n, L, meta.p))
        _check_shape("TrajectoryBatch", "U", self.U, (n, L, meta.q))
        if set(self.scalars) != set(meta.scalar_names):
            raise ValueError(f"TrajectoryBatch.scalars: batch has {sorted(self.scalars)}, meta.scalar_names has {sorted(meta.scalar_names)}")
        if set(self.extras) != set(meta.extra_names):
            raise ValueError(f"TrajectoryBatch.extras: batch has {sorted(self.extras)}, meta.extra_names has {sorted(meta.extra_names)}")
        for k, v in self.extras.items():
            _check_shape("TrajectoryBatch", f"extras[{k!r}]", v, (n, L, len(meta.extra_names[k])))
        return self

    def _rebuild(self, kwargs, index_fn, batches=None):
        if batches is None:
            extras = {k: index_fn(v) for k, v in self.extras.items()}
            scalars = {k: index_fn(v) for k, v in self.scalars.items()}
        else:
            keys = set(self.extras)
            for b in batches:
                if set(b.extras) != keys:
                    raise ValueError(f"TrajectoryBatch.extras: {sorted(b.extras)} vs {sorted(keys)} across batches")
            extras = {k: np.concatenate([b.extras[k] for b in batches]) for k in self.extras}
            if any(set(b.scalars) != set(self.scalars) for b in batches):
                raise ValueError("TrajectoryBatch.scalars: different scalar names across batches")
            scalars = {k: np.concatenate([b.scalars[k] for b in batches]) for k in self.scalars}
        return TrajectoryBatch(iteration=self.iteration, extras=extras, scalars=scalars, **kwargs)

    @classmethod
    def from_rows(cls, meta: ShardMeta, rows: Sequence[Mapping[str, Any]]) -> "TrajectoryBatch":
        """Build from one dict per task (X as [L_T, p], tau as [m] or {name: value}, ...).

        Required keys: task_id, tau, X, U, T, status, outcome, start, iterations, solve_time_s,
        wall_time_s, cost, guide_distance. Optional (all rows or none): Z_X, Z_T, lam_X, lam_T,
        extras ({name: [L_T, k]}), scalars ({name: float}, as meta.scalar_names), iteration.
        """
        rows = list(rows)
        allowed = set(_ROW_REQUIRED) | set(_ROW_OPTIONAL) | {"extras", "scalars", "iteration"}
        expect = {"tau": (meta.m,), "X": (meta.L_T, meta.p), "U": (meta.L_T, meta.q),
                  "Z_X": (meta.L_T, meta.p), "lam_X": (meta.L_T, meta.p)}
        present = {k for k in _ROW_OPTIONAL if rows and k in rows[0]}
        columns: dict[str, list] = {k: [] for k in (*_ROW_REQUIRED, *present)}
        extras: dict[str, list] = {k: [] for k in meta.extra_names}
        scalars: dict[str, list] = {k: [] for k in meta.scalar_names}
        for i, row in enumerate(rows):
            unknown = set(row) - allowed
            if unknown:
                raise ValueError(f"row {i}: unknown keys {sorted(unknown)}")
            missing = [k for k in _ROW_REQUIRED if k not in row]
            if missing:
                raise ValueError(f"row {i}: missing {missing}")
            if {k for k in _ROW_OPTIONAL if k in row} != present:
                raise ValueError(f"row {i}: optional fields {sorted(k for k in _ROW_OPTIONAL if k in row)} differ from row 0's {sorted(present)}")
            if "iteration" in row and int(row["iteration"]) != meta.iteration:
                raise ValueError(f"row {i}: iteration {row['iteration']} but meta.iteration is {meta.iteration}")
            for k in columns:
                value = row[k]
                if k == "tau" and isinstance(value, Mapping):
                    absent = [p for p in meta.param_names if p not in value]
                    if absent or len(value) != meta.m:
                        raise ValueError(f"row {i}: tau keys {sorted(value)} do not match param_names {meta.param_names}")
                    value = [value[p] for p in meta.param_names]
                if k in expect:
                    value = np.asarray(value, dtype=np.float64)
                    if value.shape != expect[k]:
                        raise ValueError(f"row {i}: {k} has shape {value.shape}, expected {expect[k]}")
                columns[k].append(value)
            row_extras = dict(row.get("extras") or {})
            if set(row_extras) != set(meta.extra_names):
                raise ValueError(f"row {i}: extras {sorted(row_extras)} do not match meta.extra_names {sorted(meta.extra_names)}")
            for k, v in row_extras.items():
                v = np.asarray(v, dtype=np.float64)
                shape = (meta.L_T, len(meta.extra_names[k]))
                if v.shape != shape:
                    raise ValueError(f"row {i}: extras[{k!r}] has shape {v.shape}, expected {shape}")
                extras[k].append(v)
            row_scalars = dict(row.get("scalars") or {})
            if set(row_scalars) != set(meta.scalar_names):
                raise ValueError(f"row {i}: scalars {sorted(row_scalars)} do not match meta.scalar_names {meta.scalar_names}")
            for k, v in row_scalars.items():
                scalars[k].append(float(v))

        def stack(k: str, values: list, tail: tuple[int, ...]) -> np.ndarray:
            return np.stack(values) if values else np.zeros((0, *tail))

        kw: dict[str, Any] = {}
        for k, values in columns.items():
            if k in expect:
                kw[k] = stack(k, values, expect[k])
            else:
                dtype, _ = cls._SPEC[k]
                kw[k] = np.asarray(values, dtype=dtype) if values else np.zeros(0, dtype=dtype)
        ex = {k: stack(k, v, (meta.L_T, len(meta.extra_names[k]))) for k, v in extras.items()}
        sc = {k: np.asarray(v, dtype=np.float64) for k, v in scalars.items()}
        return cls(iteration=meta.iteration, extras=ex, scalars=sc, **kw).validate(meta)

    def to_rows(self) -> list[dict[str, Any]]:
        """Inverse of from_rows (numpy scalars converted to Python ones)."""
        out = []
        for i in range(len(self)):
            row: dict[str, Any] = {"iteration": self.iteration}
            for k, v in self._per_row().items():
                if v is None:
                    continue
                row[k] = v[i] if v.ndim > 1 else v[i].item()
            row["extras"] = {k: v[i] for k, v in self.extras.items()}
            row["scalars"] = {k: float(v[i]) for k, v in self.scalars.items()}
            out.append(row)
        return out


def value_counts(values: Any) -> dict[str, int]:
    """{value: count} of a column (outcome, start, status): what shard reports and summaries count."""
    vals, cnt = np.unique(np.asarray(values, dtype=str), return_counts=True)
    return {str(v): int(c) for v, c in zip(vals, cnt)}
