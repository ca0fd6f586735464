"""Error metrics of predicted trajectories (the paper's norm-inf error and its summaries).

* :func:`norm_inf_error`: per task, the max over time samples and the chosen state channels of
  ``|X_pred - X_ref|`` (the paper reports it on the joint positions).
* :func:`summarize_errors`: n, mean, median, mode, p90, p95, max and the fractions above thresholds.
  The *mode* of this continuous distribution is the argmax of a Gaussian kernel density estimate of
  the error itself (:func:`kde_mode`, Silverman's rule-of-thumb bandwidth), evaluated on a fine grid
  over [0, the 0.99 quantile]; the summary names it under ``mode_estimator``
  (:data:`MODE_ESTIMATOR`).  The earlier estimator, the peak of a histogram of ``log10(error)``
  (:func:`histogram_mode`, kept for comparison), is the mode of log10(error): for log-normal errors
  that is the *median* exp(mu), not the mode exp(mu - sigma^2) of the error.
* :func:`paired_bootstrap_ci`: percentile bootstrap CI of ``stat(a) - stat(b)`` over the same test
  tasks, resampling task indices jointly (so the pairing is kept).
* :func:`format_table`: a plain-text table.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

__all__ = [
    "MODE_BINS",
    "MODE_ESTIMATOR",
    "MODE_GRID",
    "format_table",
    "histogram_mode",
    "kde_mode",
    "norm_inf_error",
    "paired_bootstrap_ci",
    "seed_paired_ci",
    "summarize_errors",
    "threshold_key",
]

MODE_BINS = 50  # histogram_mode (the earlier estimator)
MODE_GRID = 2048  # kde_mode: grid points over [0, quantile 0.99]
MODE_ESTIMATOR = "gaussian KDE (Silverman bandwidth) of the error, argmax on a grid over [0, q0.99]"
_KDE_CHUNK = 4096
# Errors at or below this are clipped to it before taking log10 for the mode histogram.
_LOG_FLOOR = 1e-12


def norm_inf_error(
    X_pred: np.ndarray, X_ref: np.ndarray, channels: Sequence[int] | None = None
) -> np.ndarray:
    """max over samples and ``channels`` of |X_pred - X_ref|.

    Accepts [L_T, p] (returns shape [1]) or [n, L_T, p] (returns [n]).  ``channels`` are indices
    into the last (state) axis; ``None`` uses every channel.  NaN in the inputs gives NaN.
    """
    a = np.asarray(X_pred, dtype=np.float64)
    b = np.asarray(X_ref, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"X_pred shape {a.shape} != X_ref shape {b.shape}")
    if a.ndim == 2:
        a, b = a[None], b[None]
    if a.ndim != 3:
        raise ValueError(f"expected [L_T, p] or [n, L_T, p] arrays, got shape {a.shape}")
    if channels is not None:
        idx = np.asarray(channels, dtype=np.int64).reshape(-1)
        if idx.size == 0:
            raise ValueError("channels must not be empty")
        p = a.shape[2]
        if np.any(idx < -p) or np.any(idx >= p):
            raise ValueError(f"channels {idx.tolist()} out of range for p={p}")
        a, b = a[:, :, idx], b[:, :, idx]
    if a.shape[1] == 0 or a.shape[2] == 0:
        raise ValueError("empty trajectory (no samples or no channels)")
    # np.max propagates NaN, which is what we want (a broken prediction must not look good).
    return np.abs(a - b).max(axis=(1, 2))


def threshold_key(threshold: float) -> str:
    """``0.01 -> 'frac_above_0.01'``."""
    return f"frac_above_{float(threshold):g}"


def kde_mode(errors: np.ndarray, grid: int = MODE_GRID, upper_quantile: float = 0.99) -> float:
    """Mode of the errors: argmax of a Gaussian kernel density estimate of the error itself.

    Estimator: ``f(x) = sum_i exp(-(x - e_i)^2 / (2 h^2))`` (unnormalised) with Silverman's
    rule-of-thumb bandwidth ``h = 0.9 min(std, IQR / 1.34) n^(-1/5)`` (``std`` alone when the IQR
    is 0), evaluated on ``grid`` equal steps over [min(0, min e), quantile ``upper_quantile`` of e]
    and refined by a parabola through the grid maximum and its neighbours.  Non-finite errors are
    ignored; a single value (or all equal) is its own mode.  Silverman's robust scale is used rather
    than Scott's ``std`` because error distributions are right-skewed: on log-normal samples
    (n = 5000, 20 seeds) the mean relative bias was +1.2% (Silverman) vs +3.0% (Scott) at
    sigma = 0.5, +6.7% vs +17.7% at sigma = 0.75 and +28% vs +76% at sigma = 1; a single global
    bandwidth over-smooths the steep left flank of very skewed distributions."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    e = e[np.isfinite(e)]
    if e.size == 0:
        return math.nan
    if grid < 3:
        raise ValueError(f"grid must be >= 3 points, got {grid}")
    sd = float(e.std(ddof=1)) if e.size > 1 else 0.0
    if not sd > 0:
        return float(e[0])
    q75, q25 = np.percentile(e, [75, 25])
    scale = min(sd, (q75 - q25) / 1.34) if q75 > q25 else sd
    h = 0.9 * scale * e.size ** -0.2
    lo, hi = min(0.0, float(e.min())), float(np.quantile(e, upper_quantile))
    if not hi > lo:
        hi = float(e.max())
    x = np.linspace(lo, hi, int(grid))
    dens = np.zeros_like(x)
    for i in range(0, e.size, _KDE_CHUNK):
        dens += np.exp(-0.5 * ((x[:, None] - e[None, i : i + _KDE_CHUNK]) / h) ** 2).sum(axis=1)
    k = int(np.argmax(dens))
    if 0 < k < x.size - 1:  # parabolic refinement between the neighbours
        y0, y1, y2 = dens[k - 1], dens[k], dens[k + 1]
        denom = y0 - 2 * y1 + y2
        if denom < 0:
            return float(x[k] + 0.5 * (y0 - y2) / denom * (x[1] - x[0]))
    return float(x[k])


def histogram_mode(errors: np.ndarray, bins: int = MODE_BINS) -> float:
    """Peak of a ``bins``-bin histogram of log10(errors) (errors clipped at 1e-12), as an error.

    The earlier 'mode' (kept for comparison, not used by the summaries): it is the mode of
    log10(error), which for log-normal errors estimates the median, not the mode (:func:`kde_mode`)."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    e = e[np.isfinite(e)]
    if e.size == 0:
        return math.nan
    le = np.log10(np.maximum(e, _LOG_FLOOR))
    lo, hi = float(le.min()), float(le.max())
    if hi - lo < 1e-12:  # all equal: the mode is that value
        return float(10.0**lo) if e.max() > _LOG_FLOOR else float(e.max())
    counts, edges = np.histogram(le, bins=bins, range=(lo, hi))
    k = int(np.argmax(counts))
    return float(10.0 ** (0.5 * (edges[k] + edges[k + 1])))


def summarize_errors(
    errors: Iterable[float], thresholds: Sequence[float] = (0.01,)
) -> dict[str, Any]:
    """Summary of per-task errors: n, mean, median, mode (:func:`kde_mode`; ``mode_estimator``
    names it), p90, p95, max and ``frac_above_<thr>`` (fraction strictly above each threshold).
    Non-finite errors are left out of every statistic and counted in ``n_nonfinite``; ``n`` counts
    the finite ones."""
    e = np.asarray(list(errors) if not isinstance(errors, np.ndarray) else errors, dtype=np.float64)
    e = e.reshape(-1)
    finite = np.isfinite(e)
    f = e[finite]
    out: dict[str, Any] = {"n": int(f.size), "n_nonfinite": int((~finite).sum()), "mode_estimator": MODE_ESTIMATOR}
    if f.size == 0:
        out.update(mean=math.nan, median=math.nan, mode=math.nan, p90=math.nan, p95=math.nan, max=math.nan)
        for thr in thresholds:
            out[threshold_key(thr)] = math.nan
        return out
    out.update(
        mean=float(f.mean()),
        median=float(np.median(f)),
        mode=kde_mode(f),
        p90=float(np.percentile(f, 90)),
        p95=float(np.percentile(f, 95)),
        max=float(f.max()),
    )
    for thr in thresholds:
        out[threshold_key(thr)] = float(np.mean(f > thr))
    return out


_STATS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    # each maps [n_rows, n] -> [n_rows]
    "mean": lambda a: a.mean(axis=1),
    "median": lambda a: np.median(a, axis=1),
    "p90": lambda a: np.percentile(a, 90, axis=1),
    "max": lambda a: a.max(axis=1),
}


def paired_bootstrap_ci(
    err_a: np.ndarray,
    err_b: np.ndarray,
    statistic: str | Callable[[np.ndarray], float] = "mean",
    n_boot: int = 2000,
    alpha: float = 0.05,
    seed: int = 0,
) -> dict[str, float]:
    """Percentile bootstrap CI of ``statistic(err_a) - statistic(err_b)``.

    ``err_a`` and ``err_b`` are errors on the *same* tasks (same order); each bootstrap replicate
    draws n task indices with replacement and applies them to both arrays.  ``statistic`` is
    'mean', 'median', 'p90', 'max' or a callable on a 1-D array.  Returns ``diff`` (on the original
    sample), ``low``, ``high`` (the alpha/2 and 1 - alpha/2 quantiles), plus ``n``, ``n_boot``,
    ``alpha``.
    """
    a = np.asarray(err_a, dtype=np.float64).reshape(-1)
    b = np.asarray(err_b, dtype=np.float64).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"paired errors need equal lengths, got {a.size} and {b.size}")
    if a.size == 0:
        raise ValueError("no errors given")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("errors must be finite (drop failed tasks from both arrays first)")
    if isinstance(n_boot, bool) or not isinstance(n_boot, (int, np.integer)) or n_boot < 1:
        raise ValueError(f"n_boot must be a positive integer, got {n_boot!r}")
    if not (0.0 < alpha < 1.0):
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    if callable(statistic):
        fn = statistic

        def stat(rows: np.ndarray) -> np.ndarray:
            return np.array([float(fn(r)) for r in rows])

    elif statistic in _STATS:
        stat = _STATS[statistic]
    else:
        raise ValueError(f"statistic must be one of {sorted(_STATS)} or a callable, got {statistic!r}")

    n = a.size
    diff = float(stat(a[None])[0] - stat(b[None])[0])
    rng = np.random.default_rng(seed)
    chunk = max(1, min(n_boot, 2_000_000 // n))  # bound memory to ~2e6 indices at a time
    boots = np.empty(n_boot)
    for s in range(0, n_boot, chunk):
        k = min(chunk, n_boot - s)
        idx = rng.integers(0, n, size=(k, n))
        boots[s : s + k] = stat(a[idx]) - stat(b[idx])
    low, high = np.quantile(boots, [alpha / 2, 1 - alpha / 2])
    return {
        "diff": diff,
        "low": float(low),
        "high": float(high),
        "n": int(n),
        "n_boot": int(n_boot),
        "alpha": float(alpha),
    }


def seed_paired_ci(
    pairs: Sequence[tuple[np.ndarray, np.ndarray]],
    statistic: str = "median",
    n_boot: int = 4000,
    alpha: float = 0.05,
    seed: int = 0,
) -> dict[str, Any]:
    """A CI of ``statistic(a) - statistic(b)`` that includes the spread over seeds.

    ``pairs``: one (err_a, err_b) per run (a seed of solves and training), each on the same tasks in
    the same order within the run. Each replicate draws the runs with replacement, then each drawn
    run's tasks with replacement (a two-level bootstrap), and averages the runs' differences; so the
    interval widens with the disagreement between seeds, not only with the task sample of one
    network (with 3 runs the seed level has few distinct draws: read ``per_run`` beside it). Tasks
    where either error is not finite are dropped within their run. Returns ``diff`` (the mean over
    runs of each run's difference), ``low``, ``high``, ``per_run`` and ``n_runs``."""
    if len(pairs) == 0:
        raise ValueError("no runs given")
    if statistic not in _STATS:
        raise ValueError(f"statistic must be one of {sorted(_STATS)}, got {statistic!r}")
    stat = _STATS[statistic]
    rng = np.random.default_rng(seed)
    per_run, boots = [], []
    for a, b in pairs:
        a, b = np.asarray(a, np.float64).ravel(), np.asarray(b, np.float64).ravel()
        if a.shape != b.shape:
            raise ValueError(f"paired errors need equal lengths, got {a.size} and {b.size}")
        keep = np.isfinite(a) & np.isfinite(b)
        a, b = a[keep], b[keep]
        if a.size == 0:
            raise ValueError("a run with no task where both errors are finite")
        per_run.append(float(stat(a[None])[0] - stat(b[None])[0]))
        idx = rng.integers(0, a.size, size=(n_boot, a.size))
        boots.append(stat(a[idx]) - stat(b[idx]))
    boots = np.stack(boots)  # [runs, n_boot]
    R = len(pairs)
    pick = rng.integers(0, R, size=(n_boot, R))
    draws = boots[pick, np.arange(n_boot)[:, None]].mean(axis=1)
    low, high = np.quantile(draws, [alpha / 2, 1 - alpha / 2])
    return {"diff": float(np.mean(per_run)), "low": float(low), "high": float(high), "per_run": per_run,
            "n_runs": R, "statistic": statistic, "n_boot": int(n_boot), "alpha": float(alpha)}


def _fmt(v: Any, float_fmt: str) -> str:
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return format(float(v), float_fmt)
    return str(v)


def format_table(
    rows: Sequence[Mapping[str, Any]],
    columns: Sequence[str | tuple[str, str]] | None = None,
    float_fmt: str = ".4g",
) -> str:
    """Plain-text table.  ``columns``: keys, or ``(key, header)`` pairs; default: the keys of the
    first row.  Floats use ``float_fmt``, missing values are blank, numbers are right-aligned and
    text left-aligned.  A header line and a dashed rule come first."""
    if columns is None:
        columns = list(rows[0].keys()) if rows else []
    cols = [(c, c) if isinstance(c, str) else (c[0], c[1]) for c in columns]
    if not cols:
        return ""
    cells = [[_fmt(r.get(k), float_fmt) for k, _ in cols] for r in rows]
    numeric = [
        all(
            isinstance(r.get(k), (int, float, np.integer, np.floating)) or r.get(k) is None
            for r in rows
        )
        and any(r.get(k) is not None for r in rows)
        for k, _ in cols
    ]
    widths = [max([len(h)] + [len(row[j]) for row in cells]) for j, (_, h) in enumerate(cols)]

    def line(vals: Sequence[str]) -> str:
        parts = [
            v.rjust(w) if num else v.ljust(w) for v, w, num in zip(vals, widths, numeric)
        ]
        return "  ".join(parts).rstrip()

    out = [line([h for _, h in cols]), "  ".join("-" * w for w in widths)]
    out += [line(row) for row in cells]
    return "\n".join(out)
