"""Figures of `gtl report`, drawn on given Axes from arrays (the paper's Fig. 3, 4 and 5 analogues)."""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
from matplotlib.axes import Axes


def count_jumps(y, threshold: float, relative: float = 5.0) -> int:
    """Jumps along a sweep: adjacent differences above `threshold` AND above `relative` times the
    median adjacent difference (so a steep but continuous curve on a coarse sweep is not counted).
    NaNs (failed solves) are skipped."""
    y = np.asarray(y, float)
    y = y[np.isfinite(y)]
    if y.size < 2:
        return 0
    d = np.abs(np.diff(y))
    return int(np.sum((d > threshold) & (d > relative * np.median(d))))


def plot_trajectory_examples(ax: Axes, s, curves: Mapping[str, np.ndarray], channel: str, unit: str = ""):
    """One channel of one task against normalised time s in [0, 1]: every source (optimum, guided,
    predictions) in its own style. Returns the Line2D list."""
    styles = ["-", ":", "--", "-."]
    lines = []
    for i, (label, y) in enumerate(curves.items()):
        lines += ax.plot(s, y, styles[i % len(styles)], lw=2 if i == 0 else 1.3, label=label)
    ax.set_xlabel("normalised time t / T")
    ax.set_ylabel(f"{channel} [{unit}]" if unit else channel)
    return lines


def plot_sweep(ax: Axes, values, curves: Mapping[str, np.ndarray], parameter: str, channel: str,
               threshold: float, unit: str = "") -> dict[str, int]:
    """A channel at a fixed phase along a sweep of one task parameter, for each source; returns the
    number of jumps of each curve (see `count_jumps`), also shown in the legend."""
    jumps = {}
    for i, (label, y) in enumerate(curves.items()):
        jumps[label] = count_jumps(y, threshold)
        ax.plot(values, y, ".-" if i == 0 else "-", ms=3, lw=1.2, label=f"{label} ({jumps[label]} jumps)")
    ax.set_xlabel(parameter)
    ax.set_ylabel(f"{channel} [{unit}]" if unit else channel)
    ax.legend(fontsize="small")
    return jumps


def plot_error_distributions(ax: Axes, errors: Mapping[str, np.ndarray], threshold: float | None = None,
                             unit: str = "", title: str = ""):
    """Box plots of per-task errors, one per model (log scale), with the tolerance line."""
    labels = list(errors)
    data = [np.asarray(errors[k], float)[np.isfinite(errors[k])] for k in labels]
    data = [d[d > 0] if d.size else np.array([np.nan]) for d in data]
    ax.boxplot(data, showfliers=True, whis=(5, 95))
    ax.set_xticks(range(1, len(labels) + 1), labels, rotation=20, ha="right", fontsize="small")
    ax.set_yscale("log")
    if threshold is not None:
        ax.axhline(threshold, color="0.3", ls=":", lw=1)
    ax.set_ylabel(f"norm-inf error [{unit}]" if unit else "norm-inf error")
    if title:
        ax.set_title(title, fontsize="small")


def plot_training_curves(ax: Axes, curves: Mapping[str, tuple[Sequence[float], Sequence[float]]], xlabel: str,
                         ylabel: str):
    """One curve per (iteration, quantity): validation loss or metric against steps or epochs."""
    for label, (x, y) in curves.items():
        y = np.asarray(y, float)
        ax.plot(x, y, label=label, lw=1.2)
    if any(np.nanmin(np.asarray(y, float)) > 0 for _, y in curves.values() if len(y)):
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if curves:
        ax.legend(fontsize="small")


def _edge_segment(rows, cols, i, j, i2, j2):
    """The cell edge between grid cells (i, j) and (i2, j2) of a map with `rows` (y) and `cols` (x)."""
    if i2 > i:  # neighbours along the rows: a horizontal edge
        y = 0.5 * (rows[i] + rows[i2])
        dx = 0.5 * (cols[1] - cols[0]) if len(cols) > 1 else 0.01
        return [cols[j] - dx, cols[j] + dx], [y, y]
    x = 0.5 * (cols[j] + cols[j2])
    dy = 0.5 * (rows[1] - rows[0]) if len(rows) > 1 else 0.01
    return [x, x], [rows[i] - dy, rows[i] + dy]


# How a cell without a value is marked on a task map (outcome -> marker): not interpolated, not hidden.
NO_VALUE_MARKERS = {"infeasible": "x", "failed": "+"}


def plot_task_map(ax: Axes, rows, cols, value, ok, jumps=(), unresolved=(), row_label: str = "",
                  col_label: str = "", cmap: str = "viridis", outcome=None, vmin=None, vmax=None):
    """A task-space map on `ax`: `value` [len(rows), len(cols)] (rows on the y axis), cells without
    a value (`ok` False) grey and never interpolated; with `outcome` [len(rows), len(cols)] the
    'infeasible' cells marked x and the 'failed' ones + (black markers, a scatter each). The
    discontinuities `jumps` [(i, j, i2, j2, ...)] are red cell edges, the `unresolved` candidates
    dashed orange (gtl_pipeline/plotting/jumps.py). Returns the mappable (for a colorbar)."""
    rows, cols = np.asarray(rows, float), np.asarray(cols, float)
    ok = np.asarray(ok, bool)
    img = np.where(ok, np.asarray(value, float), np.nan)
    m = ax.pcolormesh(cols, rows, img, shading="nearest", cmap=cmap, vmin=vmin, vmax=vmax)
    ax.set_facecolor("0.8")
    if outcome is not None:
        outcome = np.asarray(outcome)
        for name, marker in NO_VALUE_MARKERS.items():
            ii, jj = np.nonzero((outcome == name) & ~ok)
            if ii.size:
                ax.scatter(cols[jj], rows[ii], marker=marker, color="k", s=18, lw=1.0, label=name)
    for e in jumps:
        xs, ys = _edge_segment(rows, cols, *e[:4])
        ax.plot(xs, ys, color="C3", lw=2.0)
    for e in unresolved:
        xs, ys = _edge_segment(rows, cols, *e[:4])
        ax.plot(xs, ys, color="C1", lw=1.2, ls="--")
    ax.set_xlabel(col_label)
    ax.set_ylabel(row_label)
    return m
