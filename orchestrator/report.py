"""`gtl report RUN_DIR [RUN_DIR ...]`: PNG figures and a Markdown summary of evaluated runs.

- fig_trajectories.png: report channels of sampled held-out tasks: optimum, guided solution and the
  predictions of the first and last model (the paper's Fig. 3);
- fig_continuity.png: one channel at 20% of the trajectory along a sweep of one task parameter
  (others at the centre of their range), for the original optima (cold solves), the guided solutions
  of the last model and every model's predictions, with jump counts (the paper's Fig. 4);
- fig_errors.png: per-task error distributions of every model, vs original and vs guided (Fig. 5);
- fig_training.png: training curves of every iteration;
- report.md: the Table II analogue (mean, mode, > 0.01, > 0.015, median, p95, error on T, failed
  solves) against the original optima, the guided solutions and, for the last model, the two controls
  of "vs guided" (rho 0 from the prediction; rho from the cold guess), with the run's N, rho, seeds
  and wall time; then feasibility per model: the fraction of raw predictions passing each validator
  level, the same after the evaluation's repair (a few iterations of the original NLP from the
  prediction) with its converged fraction, median iterations and distance moved, and the failing
  checks by count. Failed solves count as +inf errors (orchestrator/evaluation.py says how each
  statistic treats them). With several run directories (training seeds) each statistic is given as
  mean +- standard deviation over the runs, check counts summed over them.

The sweep's solves land in RUN_DIR/evaluation/sweep_<parameter>/ like every other evaluation solve
(a re-run computes nothing new). Run `gtl evaluate` first.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from orchestrator.evaluation import summarize_with_failures
from orchestrator.run import Run, open_run
from orchestrator.sampling import SWEEP_ITERATION, TASK_ID_STRIDE, central
from orchestrator.tasks import TaskSet
from storage.atomic import atomic_write_bytes

REPORT_THRESHOLDS = (0.01, 0.015)  # the paper's columns (0.01 rad: the real robot's tracking tolerance)
PHASE = 0.2  # the continuity figure samples each trajectory at 20% of its duration (as the paper's Fig. 4)


def _load_results(rd) -> tuple[dict, dict]:
    path, errors = rd.evaluation_file("results"), rd.evaluation_file("errors")
    if not path.exists() or not errors.exists():
        raise FileNotFoundError(f"{path}: run `gtl evaluate --run-dir {rd.root}` first")
    npz = np.load(errors)
    return json.loads(path.read_text()), {k: npz[k] for k in npz.files}


REFERENCES = ("original", "guided", "rho0_warm", "guided_cold")  # the last two: controls of vs guided


def _spread(values) -> tuple[float, float | None]:
    """Mean and standard deviation over runs (+inf stays +inf: a run with a failed solve)."""
    v = np.array(values, float)
    if np.isinf(v).any():
        return math.inf, None
    if np.isnan(v).all():
        return math.nan, None
    return float(np.nanmean(v)), (float(np.nanstd(v)) if len(v) > 1 else None)


def _table(runs: list[tuple[dict, dict]]) -> list[dict]:
    """Per model and reference: statistics per run (failed solves: +inf, counted), then mean and
    spread over runs."""
    models = list(dict.fromkeys(r["model"] for res, _ in runs for r in res["rows"]))
    rows = []
    for model in models:
        for ref in REFERENCES:
            per_run = []
            for _, err in runs:
                key = f"{model}__vs_{ref}"
                if key not in err:
                    continue
                s = summarize_with_failures(err[key], REPORT_THRESHOLDS)
                tk = f"{model}__T_vs_{ref}"
                eT = err[tk][~np.isnan(err[tk])] if tk in err else np.zeros(0)
                s["T_mean_abs"] = float(np.mean(eT)) if eT.size else float("nan")
                per_run.append(s)
            if not per_run or all(p["n"] == 0 for p in per_run):
                continue  # e.g. baselines have no guided solves
            row = {"model": model, "vs": ref, "runs": len(per_run), "n": per_run[0]["n"],
                   "failed": int(sum(p["failed"] for p in per_run))}
            for col in ("mean", "mode", "frac_above_0.01", "frac_above_0.015", "median", "p95", "T_mean_abs"):
                row[col] = _spread([p[col] for p in per_run])
            rows.append(row)
    return rows


def _feasibility_rows(runs: list[tuple[dict, dict]]) -> list[dict]:
    """Per model: raw and repaired pass fractions per validator level, the repair's converged
    fraction, median iterations and distance moved (mean, spread over runs) and the failing checks
    by count (summed over runs)."""
    models = list(dict.fromkeys(m for res, _ in runs for m in res.get("prediction_feasibility", {})))
    out = []
    for m in models:
        raws = [res["prediction_feasibility"][m] for res, _ in runs if m in res.get("prediction_feasibility", {})]
        reps = [res["repaired_feasibility"][m] for res, _ in runs if m in res.get("repaired_feasibility", {})]
        row: dict = {"model": m, "runs": len(raws)}
        for tag, entries in (("raw", raws), ("repaired", reps)):
            levels = list(dict.fromkeys(lv for e in entries for lv in (e.get("levels") or {})))
            if not levels and entries and entries[0].get("pass_fraction") is not None:
                levels, entries = ["executable"], [{**e, "levels": {"executable": e["pass_fraction"]}} for e in entries]
            row[tag] = {lv: _spread([e["levels"].get(lv) if e["levels"].get(lv) is not None else np.nan
                                     for e in entries]) for lv in levels}
            checks: dict = {}
            for e in entries:
                for k, v in (e.get("failed_checks") or {}).items():
                    checks[k] = checks.get(k, 0) + int(v)
            row[f"{tag}_failed_checks"] = dict(sorted(checks.items(), key=lambda kv: -kv[1]))
        if reps:
            row.update(repair_budget=sorted({int(e["budget"]) for e in reps}), repair_runs=len(reps),
                       converged=_spread([e["converged_fraction"] for e in reps]),
                       iterations_median=_spread([e["iterations_median"] for e in reps]),
                       moved_median=_spread([e["moved_median"] for e in reps]))
        out.append(row)
    return out


def _fmt(v: tuple[float, float | None], pct: bool = False) -> str:
    mean, sd = v
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return ""
    f = (lambda x: f"{100 * x:.1f}%") if pct else (lambda x: f"{x:.3g}")
    return f(mean) if sd is None else f"{f(mean)} ± {f(sd)}"


VS_LABELS = {"original": "original", "guided": "guided",
             "rho0_warm": "control: rho 0 from the prediction", "guided_cold": "control: rho from the cold guess"}


def _markdown_table(rows: list[dict], unit: str) -> str:
    head = ["model", "vs", "runs", "n", "failed", f"mean [{unit}]", f"mode [{unit}]", "> 0.01", "> 0.015",
            f"median [{unit}]", f"p95 [{unit}]", "error on T [s]"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["model"], VS_LABELS.get(r["vs"], r["vs"]), str(r["runs"]), str(r["n"]), str(r.get("failed", "")),
                 _fmt(r["mean"]), _fmt(r["mode"]), _fmt(r["frac_above_0.01"], True), _fmt(r["frac_above_0.015"], True),
                 _fmt(r["median"]), _fmt(r["p95"]), _fmt(r["T_mean_abs"])]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def _checks_text(counts: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in counts.items()) or "none"


def _markdown_feasibility(rows: list[dict], unit: str) -> str:
    raw_levels = list(dict.fromkeys(lv for r in rows for lv in r["raw"]))
    rep_levels = list(dict.fromkeys(lv for r in rows for lv in r["repaired"]))
    head = (["model", "runs"] + [f"raw: {lv}" for lv in raw_levels] + [f"repaired: {lv}" for lv in rep_levels]
            + (["repair converged", "repair iterations (median)", f"moved (median) [{unit}]"] if rep_levels else [])
            + ["failing checks (raw)"] + (["failing checks (repaired)"] if rep_levels else []))
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    blank = (None, None)
    for r in rows:
        cells = [r["model"], str(r["runs"])]
        cells += [_fmt(r["raw"].get(lv, blank), True) for lv in raw_levels]
        cells += [_fmt(r["repaired"].get(lv, blank), True) for lv in rep_levels]
        if rep_levels:
            has = "converged" in r
            cells += ([_fmt(r["converged"], True), _fmt(r["iterations_median"]), _fmt(r["moved_median"])] if has
                      else ["", "", ""])
        cells.append(_checks_text(r["raw_failed_checks"]))
        if rep_levels:
            cells.append(_checks_text(r["repaired_failed_checks"]) if "converged" in r else "")
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def _sweep(ctx, parameter: str, n: int) -> tuple[np.ndarray, TaskSet]:
    space = central(ctx.problem.task_space, ctx.cfg.evaluation.central_fraction)
    names = space.names
    if parameter not in names:
        raise ValueError(f"sweep parameter {parameter!r} is not a task parameter ({names})")
    j = names.index(parameter)
    tau = np.tile(0.5 * (space.low + space.high), (n, 1))
    tau[:, j] = np.linspace(space.low[j], space.high[j], n)
    ids = SWEEP_ITERATION * TASK_ID_STRIDE + np.arange(n, dtype=np.int64)
    return tau[:, j], TaskSet(ids, tau)


def write_report(run_dirs, out_dir: str | os.PathLike | None = None, n_sweep: int = 101, n_examples: int = 3,
                 show_progress: bool = True) -> Path:
    """Figures and report.md of one run (or several seeds of one setting); returns the Markdown path.
    `run_dirs`: paths or open Runs (the first is the one solved into and reported on)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    from gtl_pipeline.plotting.report_figures import (plot_error_distributions, plot_sweep, plot_training_curves,
                                                      plot_trajectory_examples)
    from gtl_pipeline.training import load_checkpoint
    from orchestrator.evaluation import EV, solve_set

    ctxs = [r if isinstance(r, Run) else open_run(r, show_progress=show_progress if i == 0 else False,
                                                  solves=i == 0, create=False)
            for i, r in enumerate(run_dirs)]
    ctx = ctxs[0]
    run_dirs = [c.rd.root for c in ctxs]
    rd, cfg, problem, bundle, method = ctx.rd, ctx.cfg, ctx.problem, ctx.bundle, ctx.method
    out = Path(out_dir) if out_dir else rd.report_dir()
    out.mkdir(parents=True, exist_ok=True)
    runs = [_load_results(c.rd) for c in ctxs]
    result, errors = runs[0]
    unit = bundle.metric.unit
    models = {m: k for m, k in result["models"].items() if k is not None}
    first, last = min(models.values()), max(models.values())
    nets = {m: load_checkpoint(rd.checkpoint(k))[0] for m, k in models.items()}
    last_name = method.label(last)
    channels = bundle.report_channel_names(problem)
    metric_channels = set(bundle.error_channel_names(problem))
    thr = cfg.evaluation.thresholds[0]

    # Fig. 3: sampled held-out tasks
    originals = rd.evaluation_shards("originals", "trajectories", EV).read_trajectories()
    originals = originals.select(np.argsort(originals.task_id))
    guided_sets = rd.evaluation_sets(f"guided_{last_name}_")
    guided = None
    if guided_sets:
        guided = rd.evaluation_shards(guided_sets[-1], "trajectories", EV).read_trajectories()
        guided = guided.select(np.argsort(guided.task_id))
    picks = np.linspace(0, len(originals) - 1, min(n_examples, len(originals))).astype(int)
    shown = {name: nets[name].predict(originals.tau[picks]) for name in (method.label(first), last_name)}
    s = np.linspace(0, 1, problem.L_T)
    fig = Figure(figsize=(4 * len(channels), 2.6 * len(picks)), layout="constrained")
    axes = np.atleast_2d(fig.subplots(len(picks), len(channels), squeeze=False))
    for r, i in enumerate(picks):
        for c, ch in enumerate(channels):
            ci = problem.state_names.index(ch)
            curves = {"optimum": originals.X[i, :, ci]}
            if guided is not None:
                curves[f"guided ({last_name})"] = guided.X[i, :, ci]
            curves.update({name: X[r, :, ci] for name, (X, _) in shown.items()})
            plot_trajectory_examples(axes[r, c], s, curves, ch, unit if ch in metric_channels else "")
            axes[r, c].set_title(f"task {int(originals.task_id[i])}", fontsize="small")
    axes[0, 0].legend(fontsize="x-small")
    fig.savefig(out / "fig_trajectories.png", dpi=110)

    # Fig. 4: continuity along a sweep
    parameter = bundle.sweep_parameter or problem.task_space.names[0]
    values, sweep = _sweep(ctx, parameter, n_sweep)
    sw_orig = solve_set(ctx, f"sweep_{parameter}_originals", sweep, SWEEP_ITERATION)
    Z_X, Z_T = nets[last_name].predict(sweep.tau)
    from storage.atomic import sha256_file

    key = sha256_file(rd.checkpoint(last))[:10]
    sw_guided = solve_set(ctx, f"sweep_{parameter}_guided_{last_name}_{key}", sweep, SWEEP_ITERATION,
                        Z_X=Z_X, Z_T=Z_T, rho=method.guidance_rho)
    ch = channels[0]
    ci = problem.state_names.index(ch)
    at = int(round(PHASE * (problem.L_T - 1)))
    ok_o, ok_g = sw_orig.converged, sw_guided.converged
    curves = {"original optima": np.where(ok_o, sw_orig.X[:, at, ci], np.nan),
              f"guided ({last_name})": np.where(ok_g, sw_guided.X[:, at, ci], np.nan)}
    for name, net in nets.items():
        curves[f"prediction {name}"] = net.predict(sweep.tau)[0][:, at, ci]
    fig = Figure(figsize=(7, 4), layout="constrained")
    jumps = plot_sweep(fig.subplots(), values, curves, parameter, f"{ch} at {PHASE:.0%} of the step", thr,
                       unit if ch in metric_channels else "")
    fig.savefig(out / "fig_continuity.png", dpi=110)

    # Fig. 5: error distributions per iteration
    names = list(dict.fromkeys(k.split("__")[0] for k in errors))
    fig = Figure(figsize=(11, 4), layout="constrained")
    ax_o, ax_g = fig.subplots(1, 2)
    plot_error_distributions(ax_o, {m: errors[f"{m}__vs_original"] for m in names}, thr, unit, "vs original optimum")
    plot_error_distributions(ax_g, {m: errors[f"{m}__vs_guided"] for m in names}, thr, unit, "vs guided solution")
    fig.savefig(out / "fig_errors.png", dpi=110)

    # training curves
    curves, xlabel = {}, "epoch"
    for k in sorted(models.values()):
        path = rd.training_path(k)
        if not path.exists():
            continue
        hist = json.loads(path.read_text()).get("history") or []
        xkey = "step" if hist and "step" in hist[0] else "epoch"
        xlabel = xkey
        for q in [q for q in (hist[0] if hist else {}) if q.startswith("val") and isinstance(hist[0][q], (int, float))]:
            pts = [(h[xkey], h[q]) for h in hist if isinstance(h.get(q), (int, float))]
            if pts:
                curves[f"W^{k} {q}"] = tuple(zip(*pts))
    fig = Figure(figsize=(7, 4), layout="constrained")
    plot_training_curves(fig.subplots(), curves, xlabel, "validation loss / metric")
    fig.savefig(out / "fig_training.png", dpi=110)

    # report.md
    feas_rows = _feasibility_rows(runs)
    budgets = sorted({b for r in feas_rows for b in r.get("repair_budget", [])})
    manifest = rd.load()
    wall = sum(float(v.get("wall_s", 0.0)) for v in manifest["iterations"].values())
    seeds = [(c.cfg.gtl.seed, c.cfg.training.seed) for c in ctxs]
    md = [f"# {problem.name}: {method.name} ({rd.root.name})", "",
          f"- runs: {len(run_dirs)} ({', '.join(str(r) for r in run_dirs)}); seeds (gtl, training): {seeds}",
          f"- N = {cfg.gtl.n_tasks} tasks per iteration, iterations {sorted(models.values())}, rho = {method.guidance_rho}, "
          f"gamma = {cfg.gtl.gamma}, alpha = {cfg.gtl.alpha}",
          f"- held-out test tasks: {result['n_test']} (seed {result.get('seed')}, central fraction "
          f"{result.get('central_fraction', 1.0)}); error: norm-inf over {', '.join(result['error_channels'])} [{unit}]",
          f"- wall time of the iterations (first run): {wall:.0f} s", "",
          "## Table II analogue", "",
          "Failed solves are errors of +inf (counted in `failed`; the mean is then +inf, medians and "
          "fractions count them). The two controls separate what pulls the guided solution towards the "
          "prediction: the start point alone (rho 0 from the prediction) and the penalty alone (rho from "
          "the cold guess).", "", _markdown_table(_table(runs), unit), "",
          "## Feasibility", "",
          "Fraction of the test predictions passing the problem's validator, per level ('executable' = every "
          "check at the strict tolerances; the problem's other levels, e.g. 'dynamic' = physically realisable "
          "within stated distances), raw and after a repair of "
          + (f"<= {', '.join(map(str, budgets))} iterations" if budgets else "(none: evaluation.repair_iterations = 0)")
          + " of the original NLP from the prediction (the returned point validated like a prediction, converged "
          "or not); failing checks by count.", "", _markdown_feasibility(feas_rows, unit), "",
          "## Figures", "",
          "![trajectories](fig_trajectories.png)", "",
          "![continuity](fig_continuity.png)", "",
          f"Jumps (adjacent differences > {thr} {unit} and > 5x the median one) along {parameter} ({n_sweep} values): "
          + ", ".join(f"{k}: {v}" for k, v in jumps.items()), "",
          "![errors](fig_errors.png)", "", "![training](fig_training.png)", ""]
    path = out / "report.md"
    atomic_write_bytes(path, "\n".join(md).encode())
    atomic_write_bytes(out / "report.json", json.dumps({"table": _table(runs), "feasibility": feas_rows, "jumps": jumps},
                                                       default=float).encode())
    return path
