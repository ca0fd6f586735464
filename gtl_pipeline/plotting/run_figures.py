"""The figure of a run's evaluation, from arrays (orchestrator.evaluation.evaluation_figure loads them)."""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from .core import plot_error_histogram


def evaluation_figure(errors: Mapping[str, Mapping[str, np.ndarray]], examples: Sequence[Mapping], *,
                      threshold: float, unit: str = "", channel_name: str = "", title: str = "",
                      figsize=(12, 4.2)) -> Figure:
    """Left: held-out error histograms of every model (vs original optimum, vs guided solution).
    Right: the error channel of a few test tasks: original optimum and each model's prediction.

    `errors[model]` has `vs_original` and `vs_guided` arrays; each example has `t`, `x` (the optimum)
    and `predictions` {model: (t, x)}."""
    fig = Figure(figsize=figsize, layout="constrained")
    ax_o, ax_g, ax_t = fig.subplots(1, 3)
    plot_error_histogram(ax_o, {m: e["vs_original"] for m, e in errors.items()}, threshold=threshold, unit=unit)
    ax_o.set_title("prediction vs original optimum", fontsize="small")
    plot_error_histogram(ax_g, {m: e["vs_guided"] for m, e in errors.items()}, threshold=threshold, unit=unit)
    ax_g.set_title("prediction vs guided solution (closest feasible)", fontsize="small")
    for j, ex in enumerate(examples):
        ax_t.plot(ex["t"], ex["x"], "-", color=f"C{j}", lw=2, label="optimum" if j == 0 else None)
        for style, (name, (t, x)) in zip(("--", ":", "-."), ex["predictions"].items()):
            ax_t.plot(t, x, style, color=f"C{j}", label=name if j == 0 else None)
    ax_t.set_xlabel("t [s]")
    ax_t.set_ylabel(f"{channel_name} [{unit}]" if unit else channel_name)
    ax_t.set_title(f"{len(examples)} held-out tasks", fontsize="small")
    ax_t.legend(fontsize="small")
    if title:
        fig.suptitle(title, fontsize="medium")
    return fig
