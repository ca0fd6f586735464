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
