"""Figures of a whole run, built from what `gtl evaluate` stored (no solving, no pyplot)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from .core import plot_error_histogram


def evaluation_figure(run_dir, n_examples: int = 3, figsize=(12, 4.2)) -> Figure:
    """Left: held-out error histograms of every model (vs original optimum, vs guided solution).
    Right: the error channel of a few test tasks: original optimum and each model's prediction."""
    from gtl_pipeline.config import parse_config
    from gtl_pipeline.training import load_checkpoint
    from orchestrator.iteration import load_trajectories
    from storage import RunDir

    rd = RunDir(run_dir)
    errors_path = rd.evaluation_dir() / "errors.npz"
    if not errors_path.exists():
        raise FileNotFoundError(f"{errors_path}: run `gtl evaluate --run-dir {run_dir}` first")
    cfg = parse_config(rd.config())
    problem = cfg.make_problem()
    errors = np.load(errors_path)
    models = list(dict.fromkeys(k.split("__")[0] for k in errors.files))
    fig = Figure(figsize=figsize, layout="constrained")
    ax_o, ax_g, ax_t = fig.subplots(1, 3)
    thr = cfg.evaluation.thresholds[0]
    unit = "rad" if problem.name in ("swingup", "talos_walk") else ""
    plot_error_histogram(ax_o, {m: errors[f"{m}__vs_original"] for m in models}, threshold=thr, unit=unit)
    ax_o.set_title("prediction vs original optimum", fontsize="small")
    plot_error_histogram(ax_g, {m: errors[f"{m}__vs_guided"] for m in models}, threshold=thr, unit=unit)
    ax_g.set_title("prediction vs guided solution (closest feasible)", fontsize="small")

    originals = load_trajectories(rd, 0, rd.evaluation_dir() / "originals" / "trajectories")
    originals = originals.select(np.argsort(originals.task_id))
    ch = problem.error_channels[0]
    picks = np.linspace(0, len(originals) - 1, n_examples).astype(int)
    nets = {"regression": rd.checkpoint_path(0)}
    done = rd.completed_iterations()
    if done and done[-1] > 0:
        nets[f"gtl0_iter{done[-1]}"] = rd.checkpoint_path(done[-1])
    preds = {name: load_checkpoint(path)[0].predict(originals.tau[picks]) for name, path in nets.items()}
    for j, i in enumerate(picks):
        t = np.linspace(0, originals.T[i], problem.L_T)
        ax_t.plot(t, originals.X[i, :, ch], "-", color=f"C{j}", lw=2, label="optimum" if j == 0 else None)
        for style, (name, (X, T)) in zip(("--", ":"), preds.items()):
            ax_t.plot(np.linspace(0, T[j], problem.L_T), X[j, :, ch], style, color=f"C{j}",
                      label=name if j == 0 else None)
    ax_t.set_xlabel("t [s]")
    ax_t.set_ylabel(problem.state_names[ch])
    ax_t.set_title(f"{n_examples} held-out tasks", fontsize="small")
    ax_t.legend(fontsize="small")
    fig.suptitle(f"{problem.name}: {Path(run_dir).name}", fontsize="medium")
    return fig
