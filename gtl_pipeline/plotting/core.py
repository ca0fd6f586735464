"""Generic trajectory figures. Every function draws on Axes it is given and returns its artists;
none calls ``plt.show()`` or touches pyplot's global state."""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
from matplotlib.axes import Axes


def _as_axes_list(axes, n: int) -> list[Axes]:
    if isinstance(axes, Axes):
        axes = [axes]
    axes = list(np.asarray(axes, dtype=object).ravel())
    if len(axes) < n:
        raise ValueError(f"need {n} axes, got {len(axes)}")
    return axes[:n]


def plot_states(ax: Axes, t, X, channels: Sequence[int], labels: Sequence[str] | None = None, **style):
    """Plot the state channels ``X[:, c]`` against ``t`` on one Axes. Returns the Line2D list."""
    t, X = np.asarray(t, float), np.asarray(X, float)
    if X.ndim != 2 or X.shape[0] != t.shape[0]:
        raise ValueError(f"X {X.shape} does not match t {t.shape}")
    labels = list(labels) if labels is not None else [f"x{c}" for c in channels]
    if len(labels) != len(channels):
        raise ValueError(f"{len(labels)} labels for {len(channels)} channels")
    lines = []
    for c, lab in zip(channels, labels):
        lines += ax.plot(t, X[:, c], label=lab, **style)
    ax.set_xlabel("t [s]")
    return lines


def plot_prediction_vs_reference(axes, t, X_pred, X_ref, channels: Sequence[int], names: Sequence[str],
                                 t_ref=None, pred_label: str = "prediction", ref_label: str = "reference"):
    """One Axes per channel: the reference (solid) and the prediction (dashed).

    ``t_ref`` defaults to ``t`` (pass it when the prediction's duration differs). Returns a list of
    ``(reference_line, prediction_line)`` per channel.
    """
    axes = _as_axes_list(axes, len(channels))
    t = np.asarray(t, float)
    t_ref = t if t_ref is None else np.asarray(t_ref, float)
    X_pred, X_ref = np.asarray(X_pred, float), np.asarray(X_ref, float)
    out = []
    for ax, c, name in zip(axes, channels, names):
        (lr,) = ax.plot(t_ref, X_ref[:, c], "-", color="k", lw=1.5, label=ref_label)
        (lp,) = ax.plot(t, X_pred[:, c], "--", color="C3", lw=1.5, label=pred_label)
        ax.set_ylabel(name)
        out.append((lr, lp))
    axes[-1].set_xlabel("t [s]")
    axes[0].legend(loc="best", fontsize="small")
    return out


def plot_error_histogram(ax: Axes, errors_by_method: Mapping[str, np.ndarray], threshold: float | None = 0.01,
                         bins: int = 40, unit: str = ""):
    """Histograms of (norm-inf) errors per method on log-spaced bins, with a threshold line.

    Non-positive errors are clipped to the smallest bin edge so they stay visible. The legend gives
    each method's fraction below the threshold. Returns ``{"hist": {method: patches}, "threshold": line}``.
    """
    arrays = {k: np.asarray(v, float).ravel() for k, v in errors_by_method.items()}
    finite = np.concatenate([a[np.isfinite(a)] for a in arrays.values()] + [np.zeros(0)])
    pos = finite[finite > 0]
    lo = pos.min() if pos.size else 1e-6
    hi = pos.max() if pos.size else 1.0
    if threshold is not None and threshold > 0:
        lo, hi = min(lo, threshold), max(hi, threshold)
    if hi <= lo:
        hi = lo * 10
    edges = np.logspace(np.log10(lo) - 0.05, np.log10(hi) + 0.05, bins + 1)
    hists = {}
    for i, (name, a) in enumerate(arrays.items()):
        a = np.clip(a[np.isfinite(a)], edges[0], edges[-1])
        label = name
        if threshold is not None and a.size:
            label = f"{name} ({100 * np.mean(a <= threshold):.0f}% <= {threshold:g})"
        _, _, patches = ax.hist(a, bins=edges, histtype="step", lw=1.5, color=f"C{i}", label=label)
        hists[name] = patches
    ax.set_xscale("log")
    ax.set_xlabel(f"error{f' [{unit}]' if unit else ''}")
    ax.set_ylabel("count")
    line = None
    if threshold is not None:
        line = ax.axvline(threshold, color="k", ls=":", lw=1.2)
    ax.legend(loc="best", fontsize="small")
    return {"hist": hists, "threshold": line}


def trajectory_figure(X, T, tau: Mapping[str, float], state_names: Sequence[str] | None = None,
                      title: str = ""):
    """A new Figure of every state against time (for problems whose bundle has no figure of its own)."""
    from matplotlib.figure import Figure

    X = np.asarray(X, float)
    names = list(state_names) if state_names is not None else [f"x{c}" for c in range(X.shape[1])]
    fig = Figure(figsize=(7, 3.5), layout="constrained")
    plot_states(fig.subplots(), np.linspace(0.0, float(T), X.shape[0]), X, range(X.shape[1]), names)
    fig.axes[0].legend(fontsize="small")
    fig.suptitle(f"{title} " + ", ".join(f"{k}={v:.3g}" for k, v in tau.items()), fontsize="small")
    return fig
