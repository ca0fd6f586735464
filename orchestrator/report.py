"""`gtl report RUN_DIR [RUN_DIR ...]`: PNG figures and a Markdown summary of evaluated runs.

- fig_trajectories.png: report channels of sampled held-out tasks: optimum, guided solution and the
  predictions of the first and last model (the paper's Fig. 3);
- fig_continuity.png: one channel at 20% of the trajectory along a sweep of one task parameter
  (others at the centre of their range), for the original optima (cold solves), the guided solutions
  of the last model and every model's predictions, with jump counts (the paper's Fig. 4). The sweep's
  parameter, range and the values of some others can be given (`--sweep-param`, `--sweep-range`,
  `--sweep-at name=value`); such a sweep draws the channel and sample where the original optima
  jump most (their largest trend-rule jump), so a sweep across a jump shows it. report.md gives,
  per curve, the jumps of whole trajectories (norm-inf over the metric channels and every sample,
  gtl_pipeline/plotting/jumps.py: above the first evaluation threshold, and by the trend rule);
- fig_map2d.png (`--map PX PY [--map-grid N]`, off by default: N^2 original solves, each with the
  problem's multistart, and N^2 guided solves): a grid over two task parameters' ranges (the test
  split's: evaluation.central_fraction applied, as the sweep and the test tasks, because the map is
  read beside the errors measured there; with the default fraction 1 the full declared range), the
  others at the centre; one panel per field (original optima, the last model's guided solutions,
  each model's predictions), infeasible and failed cells marked, not interpolated; report.md counts
  per field the adjacent pairs above the threshold, the jumps the trend of their grid line does not
  explain, the unresolved candidates and the jumps shared with the original optima;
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

The sweep's and the map's solves land in RUN_DIR/evaluation/sweep_<parameter>_<n>_<digest>_*/ and
map_<px>_<py>_<N>x<N>_<digest>_*/ (the digest of their tasks: other tasks, other folders) like every
other evaluation solve: a re-run computes nothing new (a default sweep solved before the digest was
in the name, evaluation/sweep_<parameter>_*, is reused when its tasks are the same). Run `gtl
evaluate` first.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np

from gtl_pipeline.config import ConfigError
from gtl_pipeline.metrics import seed_paired_ci
from orchestrator.evaluation import summarize_with_failures
from orchestrator.run import Run, open_run
from orchestrator.sampling import SWEEP_ITERATION, TASK_ID_STRIDE, central
from orchestrator.tasks import TaskSet
from storage.atomic import atomic_write_bytes

REPORT_THRESHOLDS = (0.01, 0.015)  # the paper's columns (0.01 rad: the real robot's tracking tolerance)
MAP_GRID = 10  # cells per axis of `--map` (the walking map of docs/walking.md was 10 x 10)
PHASE = 0.2  # the continuity figure samples each trajectory at 20% of its duration (as the paper's Fig. 4)


def _load_results(rd) -> tuple[dict, dict]:
    path, errors = rd.evaluation_file("results"), rd.evaluation_file("errors")
    if not path.exists() or not errors.exists():
        raise FileNotFoundError(f"{path}: run `gtl evaluate --run-dir {rd.root}` first")
    npz = np.load(errors)
    return json.loads(path.read_text()), {k: npz[k] for k in npz.files}


REFERENCES = ("original", "guided", "rho0_warm", "guided_cold")  # the last two: controls of vs guided


def _model_key(errors: dict, name: str) -> str | None:
    """The run's name of model `name` (the equal-data control's name carries its task count, which
    can differ between seeds: matched by its prefix)."""
    models = {k.split("__", 1)[0] for k in errors}
    if name in models:
        return name
    for family in ("regression_control", "baseline_knn"):  # a count, or a k chosen on each run's validation split
        if name.startswith(family):
            found = sorted(m for m in models if m.startswith(family))
            return found[0] if found else None
    return None


def _seed_comparisons(runs: list[tuple[dict, dict]], last: str) -> list[dict]:
    """The last model minus every other model, per reference and statistic, with an interval that
    includes the spread over the runs (seeds): `metrics.seed_paired_ci`. Empty with one run."""
    if len(runs) < 2:
        return []
    rows = []
    others = [r["model"] for r in runs[0][0]["rows"] if r["vs"] == "original" and r["model"] != last]
    for other in dict.fromkeys(others):
        for ref in ("original", "guided"):
            pairs = []
            for _, errors in runs:
                ka, kb = _model_key(errors, last), _model_key(errors, other)
                a, b = errors.get(f"{ka}__vs_{ref}"), errors.get(f"{kb}__vs_{ref}")
                if a is None or b is None or not (np.isfinite(a) & np.isfinite(b)).any():
                    break  # no such errors, or none on a common task (baselines' vs guided: no guided solves)
                pairs.append((a, b))  # failed guided solves (+inf) are left out by seed_paired_ci
            if len(pairs) != len(runs):
                continue  # a model without that reference, or missing in a run
            for stat in ("mean", "median"):
                ci = seed_paired_ci(pairs, statistic=stat)
                rows.append({"a": last, "b": other, "vs": ref, "statistic": stat, **ci})
    return rows


def _markdown_seed_comparisons(rows: list[dict], unit: str) -> str:
    lines = ["| last model minus | vs | statistic | difference (mean over seeds) | 95% interval (seeds and tasks) | per seed |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['b']} | {r['vs']} | {r['statistic']} | {r['diff']:+.2e} {unit} | "
                     f"[{r['low']:+.2e}, {r['high']:+.2e}] | {', '.join(f'{v:+.1e}' for v in r['per_run'])} |")
    return "\n".join(lines)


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


def _declared_value(space, option: str, name: str, value: float) -> float:
    """`value` of task parameter `name`, inside its declared range (ConfigError naming the option)."""
    j = space.names.index(name)
    if not (space.low[j] <= value <= space.high[j]):
        raise ConfigError(f"{option}: {name} = {value:g} is outside its declared range "
                          f"[{space.low[j]:g}, {space.high[j]:g}]")
    return float(value)


def _parameter(space, option: str, name: str) -> str:
    if name not in space.names:
        raise ConfigError(f"{option}: {name!r} is not a task parameter ({', '.join(space.names)})")
    return name


def check_options(task_space, sweep_param=None, sweep_range=None, sweep_at=None, map_params=None,
                  map_grid: int = MAP_GRID) -> None:
    """The sweep and map options against the run's declared task space, before anything is solved:
    ConfigError naming the option (the CLI's flag) on an unknown parameter, a value or range outside
    the declared one, an empty range or a grid below 2 cells per axis. `sweep_param`: the swept
    parameter (the bundle's default when the flag is not given)."""
    if sweep_param is not None:
        _parameter(task_space, "--sweep-param", sweep_param)
    if sweep_range is not None:
        lo, hi = (_declared_value(task_space, "--sweep-range", sweep_param, float(v)) for v in sweep_range)
        if not lo < hi:
            raise ConfigError(f"--sweep-range: expected LOW < HIGH, got {lo:g} {hi:g}")
    for name, value in (sweep_at or {}).items():
        _declared_value(task_space, "--sweep-at", _parameter(task_space, "--sweep-at", name), value)
    if sweep_param is not None and sweep_param in (sweep_at or {}):
        raise ConfigError(f"--sweep-at: {sweep_param} is the swept parameter (--sweep-param)")
    if map_params is not None:
        if len(map_params) != 2 or map_params[0] == map_params[1]:
            raise ConfigError(f"--map: expected two different task parameters, got {' '.join(map_params)}")
        for name in map_params:
            _parameter(task_space, "--map", name)
        if int(map_grid) < 2:
            raise ConfigError(f"--map-grid: at least 2 cells per axis, got {map_grid}")


def _sweep(ctx, parameter: str, n: int, value_range=None, at=None) -> tuple[np.ndarray, TaskSet]:
    """`n` tasks along `parameter`: over `value_range` (checked by `check_options`) or, without
    one, the test split's range (evaluation.central_fraction applied); the parameters named in
    `at` at those values, the others at the centre."""
    space = central(ctx.problem.task_space, ctx.cfg.evaluation.central_fraction)
    names = space.names
    if parameter not in names:
        raise ValueError(f"sweep parameter {parameter!r} is not a task parameter ({names})")
    j = names.index(parameter)
    tau = np.tile(0.5 * (space.low + space.high), (n, 1))
    for name, value in (at or {}).items():
        tau[:, names.index(name)] = value
    lo, hi = (space.low[j], space.high[j]) if value_range is None else map(float, value_range)
    tau[:, j] = np.linspace(lo, hi, n)
    ids = SWEEP_ITERATION * TASK_ID_STRIDE + np.arange(n, dtype=np.int64)
    return tau[:, j], TaskSet(ids, tau)


def _grid(ctx, px: str, py: str, n: int) -> tuple[np.ndarray, np.ndarray, TaskSet]:
    """n x n tasks over px (rows) x py (columns), row-major, the other parameters at the centre.
    The ranges are the test split's (evaluation.central_fraction applied, as `_sweep` without a
    range): the map is read beside the report's errors, which are measured there, and the
    networks are claimed for no more; with the default fraction 1 it is the full declared range."""
    space = central(ctx.problem.task_space, ctx.cfg.evaluation.central_fraction)
    i, j = space.names.index(px), space.names.index(py)
    rows, cols = np.linspace(space.low[i], space.high[i], n), np.linspace(space.low[j], space.high[j], n)
    tau = np.tile(0.5 * (space.low + space.high), (n * n, 1))
    tau[:, i], tau[:, j] = np.repeat(rows, n), np.tile(cols, n)
    ids = SWEEP_ITERATION * TASK_ID_STRIDE + np.arange(n * n, dtype=np.int64)
    return rows, cols, TaskSet(ids, tau)


def _set_prefix(rd, base: str, tasks: TaskSet, legacy: str | None = None) -> str:
    """The folder prefix of a task set's evaluation solves: `base` and a digest of its tasks (a
    finished shard is reused by name, so the name says which tasks). `legacy`: an older name that
    did not say them, reused when its stored tasks are exactly these (sweeps solved before)."""
    if legacy is not None:
        stored = rd.evaluation_shards(f"{legacy}_originals", "tasks", SWEEP_ITERATION).read_tasks()
        if stored and sum(len(b.task_id) for _, b in stored) == len(tasks):
            ids = np.concatenate([b.task_id for _, b in stored])
            tau = np.concatenate([b.tau for _, b in stored])
            if np.array_equal(ids, tasks.task_ids) and np.array_equal(tau, tasks.tau):
                return legacy
    digest = hashlib.sha256(np.ascontiguousarray(tasks.task_ids).tobytes()
                            + np.ascontiguousarray(tasks.tau, dtype=np.float64).tobytes()).hexdigest()[:10]
    return f"{base}_{digest}"


def _fields(ctx, prefix: str, tasks: TaskSet, nets: dict, last_name: str, last_key: str) -> dict:
    """What the sweep and the map show of one task set: the original optima and the last model's
    guided solutions (rho of the run's method, as `gtl evaluate`), solved through the evaluation's
    solve_set into evaluation/<prefix>_originals/ and <prefix>_guided_<model>_<checkpoint digest>/
    (a re-run solves nothing new), and every model's predictions. Per field: X [n, L_T, p], ok [n]
    (converged; predictions: finite) and outcome [n] (None for predictions)."""
    from orchestrator.evaluation import solve_set

    method = ctx.method
    orig = solve_set(ctx, f"{prefix}_originals", tasks, SWEEP_ITERATION)
    Z_X, Z_T = nets[last_name].predict(tasks.tau)
    guided = solve_set(ctx, f"{prefix}_guided_{last_name}_{last_key}", tasks, SWEEP_ITERATION,
                       Z_X=Z_X, Z_T=Z_T, rho=method.guidance_rho)
    fields = {"original optima": (orig.X, orig.converged, np.asarray(orig.outcome)),
              f"guided ({last_name})": (guided.X, guided.converged, np.asarray(guided.outcome))}
    for name, net in nets.items():
        X = Z_X if name == last_name else net.predict(tasks.tau)[0]
        fields[f"prediction {name}"] = (X, np.isfinite(X).all(axis=(1, 2)), None)
    return fields


def _outcome_counts(ok, outcome) -> dict:
    out = {"cells": int(np.size(ok)), "with_value": int(np.sum(ok))}
    for name in ("infeasible", "failed"):
        out[name] = 0 if outcome is None else int(np.sum((np.asarray(outcome) == name) & ~np.asarray(ok)))
    return out


def _edge(e) -> list:
    """A map pair (i, j, i2, j2, difference[, excess]) as JSON: cell indices, then the sizes."""
    return [*map(int, e[:4]), *map(float, e[4:])]


def _map_section(px: str, py: str, n: int, fields: dict, rows, cols, ch: list[int], thr: float) -> dict:
    """Counts of the map's discontinuities per field (`plotting.jumps.map_jumps` over the metric
    channels, norm-inf over every sample): adjacent pairs, those above thr, the trend rule's jumps
    and unresolved candidates, and how many of a field's jumps are also jumps of the original optima."""
    from gtl_pipeline.plotting.jumps import map_jumps

    out, orig_jumps = {}, None
    for label, (X, ok, outcome) in fields.items():
        Q = np.asarray(X, float)[:, :, ch].reshape(n, n, X.shape[1], len(ch))
        mj = map_jumps(Q, np.asarray(ok, bool).reshape(n, n), thr)
        edges = {tuple(e[:4]) for e in mj["jumps"]}
        orig_jumps = edges if orig_jumps is None else orig_jumps
        out[label] = {**_outcome_counts(ok, outcome), "pairs": mj["pairs"], "above_thr": mj["above_thr"],
                      "jumps": [_edge(e) for e in mj["jumps"]], "unresolved": [_edge(e) for e in mj["unresolved"]],
                      "jumps_shared_with_original": len(edges & orig_jumps)}
    return {"parameters": [px, py], "grid": n, "rows": list(map(float, rows)), "cols": list(map(float, cols)),
            "threshold": thr, "fields": out}


def _markdown_map(section: dict, unit: str) -> str:
    thr = section["threshold"]
    head = ["field", "cells with a value", "infeasible", "failed", "adjacent pairs", f"> {thr:g} {unit}",
            "jumps (trend rule)", "unresolved", "jumps also in the original optima"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, r in section["fields"].items():
        cells = [label, f"{r['with_value']}/{r['cells']}", str(r["infeasible"]), str(r["failed"]), str(r["pairs"]),
                 str(r["above_thr"]), str(len(r["jumps"])), str(len(r["unresolved"])),
                 str(r["jumps_shared_with_original"])]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def _map_figure(path: Path, section: dict, fields: dict, ci: int, at: int, value_label: str) -> None:
    """One panel per field (original / guided / each model's prediction) on one colour scale."""
    from matplotlib.figure import Figure

    from gtl_pipeline.plotting.report_figures import plot_task_map

    n, (px, py) = section["grid"], section["parameters"]
    values = {k: np.where(ok, np.asarray(X, float)[:, at, ci], np.nan).reshape(n, n) for k, (X, ok, _) in fields.items()}
    finite = np.concatenate([v[np.isfinite(v)] for v in values.values()])
    vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (None, None)
    fig = Figure(figsize=(3.6 * len(fields) + 1.0, 3.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(fields), sharex=True, sharey=True))
    m = None
    for ax, (label, (_, ok, outcome)) in zip(axes, fields.items()):
        r = section["fields"][label]
        m = plot_task_map(ax, section["rows"], section["cols"], values[label], np.asarray(ok).reshape(n, n),
                          r["jumps"], r["unresolved"], row_label=px, col_label=py,
                          outcome=None if outcome is None else np.asarray(outcome).reshape(n, n), vmin=vmin, vmax=vmax)
        ax.set_title(f"{label}: {len(r['jumps'])} jumps, {len(r['unresolved'])} unresolved", fontsize="small")
        if ax is not axes[0]:
            ax.set_ylabel("")
    fig.colorbar(m, ax=list(axes), label=value_label)
    fig.suptitle(f"{n} x {n} tasks, the other parameters at the centre: jumps red, unresolved orange, "
                 "no value grey (x infeasible, + failed)", fontsize="small")
    fig.savefig(path, dpi=110)


def _sweep_counts(values, fields: dict, ch: list[int], thr: float) -> dict:
    """Per field: `plotting.jumps.sweep_jumps` over the metric channels (norm-inf over every
    sample): pairs, those above thr, and the trend rule's jumps (where and how large)."""
    from gtl_pipeline.plotting.jumps import sweep_jumps

    out = {}
    for label, (X, ok, outcome) in fields.items():
        sj = sweep_jumps(values, np.asarray(X, float)[:, :, ch], ok, thr)
        out[label] = {**_outcome_counts(ok, outcome), "pairs": len(sj["pairs"]), "above_thr": len(sj["jumps"]),
                      "trend_jumps": sj["trend_jumps"], "trend_jump_sizes": sj["trend_jump_sizes"],
                      "trend_jump_pairs": sj["trend_jump_pairs"], "max_diff": sj["max_diff"]}
    return out


def _largest_jump_place(values, fields: dict, ch: list[int], thr: float) -> tuple[int, int] | None:
    """(sample, metric channel position) where the original optima's largest trend-rule jump (or,
    without one, their largest adjacent difference) is: where a sweep across a jump shows it."""
    from gtl_pipeline.plotting.jumps import largest_change, sweep_jumps

    X, ok, _ = fields["original optima"]
    Q = np.asarray(X, float)[:, :, ch]
    sj = sweep_jumps(values, Q, ok, thr)
    pairs, sizes = (sj["trend_jump_pairs"], sj["trend_jump_sizes"]) if sj["trend_jump_pairs"] else (sj["pairs"], sj["diff"])
    if not pairs:
        return None
    a, b = pairs[int(np.argmax(sizes))]
    return largest_change(Q[a], Q[b])


def _markdown_sweep(counts: dict, thr: float, unit: str) -> str:
    head = ["curve", "tasks with a value", "infeasible", "failed", "adjacent pairs", f"> {thr:g} {unit}",
            "jumps (trend rule) at"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, r in counts.items():
        where = ", ".join(f"{x:.4g} ({d:.3g})" for x, d in zip(r["trend_jumps"], r["trend_jump_sizes"])) or "none"
        out.append("| " + " | ".join([label, f"{r['with_value']}/{r['cells']}", str(r["infeasible"]), str(r["failed"]),
                                       str(r["pairs"]), str(r["above_thr"]), where]) + " |")
    return "\n".join(out)


def write_report(run_dirs, out_dir: str | os.PathLike | None = None, n_sweep: int = 101, n_examples: int = 3,
                 show_progress: bool = True, sweep_param: str | None = None, sweep_range=None,
                 sweep_at: dict | None = None, map_params=None, map_grid: int = MAP_GRID) -> Path:
    """Figures and report.md of one run (or several seeds of one setting); returns the Markdown path.
    `run_dirs`: paths or open Runs (the first is the one solved into and reported on).

    The continuity sweep varies `sweep_param` (default: the bundle's sweep_parameter) over
    `sweep_range` (default: the test split's range) with the parameters of `sweep_at` {name: value}
    fixed, the others at the centre. `map_params` (px, py): the map over a `map_grid` x `map_grid`
    grid (module docstring). Bad options raise ConfigError naming the flag before anything is solved."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    from gtl_pipeline.plotting.report_figures import (plot_error_distributions, plot_sweep, plot_training_curves,
                                                      plot_trajectory_examples)
    from gtl_pipeline.training import load_checkpoint
    from orchestrator.evaluation import EV

    ctxs = [r if isinstance(r, Run) else open_run(r, show_progress=show_progress if i == 0 else False,
                                                  solves=i == 0, create=False)
            for i, r in enumerate(run_dirs)]
    ctx = ctxs[0]
    run_dirs = [c.rd.root for c in ctxs]
    rd, cfg, problem, bundle, method = ctx.rd, ctx.cfg, ctx.problem, ctx.bundle, ctx.method
    sweep_at = {k: float(v) for k, v in (sweep_at or {}).items()}
    custom = sweep_param is not None or sweep_range is not None or bool(sweep_at)
    parameter = sweep_param or bundle.sweep_parameter or problem.task_space.names[0]
    check_options(problem.task_space, parameter, sweep_range, sweep_at, map_params, map_grid)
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

    # Fig. 4: continuity along a sweep (n_sweep = 0: none, e.g. a walking campaign that cannot spare its solves)
    from storage.atomic import sha256_file

    key = sha256_file(rd.checkpoint(last))[:10]  # the last model's solves are keyed by its checkpoint
    jumps, sweep_info = {}, None
    if n_sweep:
        values, sweep = _sweep(ctx, parameter, n_sweep, sweep_range, sweep_at)
        prefix = _set_prefix(rd, f"sweep_{parameter}_{n_sweep}", sweep, legacy=None if custom else f"sweep_{parameter}")
        sw_fields = _fields(ctx, prefix, sweep, nets, last_name, key)
        metric_idx = bundle.error_indices(problem)
        sweep_counts = _sweep_counts(values, sw_fields, metric_idx, thr)
        ch = channels[0]
        ci = problem.state_names.index(ch)
        at = int(round(PHASE * (problem.L_T - 1)))
        if custom:  # a sweep across a jump: the curve where the original optima jump most
            place = _largest_jump_place(values, sw_fields, metric_idx, thr)
            if place is not None:
                at, ci = place[0], metric_idx[place[1]]
                ch = problem.state_names[ci]
        curves = {k: np.where(ok, X[:, at, ci], np.nan) for k, (X, ok, _) in sw_fields.items()}
        fig = Figure(figsize=(7, 4), layout="constrained")
        ax = fig.subplots()
        where = f"{at / max(problem.L_T - 1, 1):.0%}"
        jumps = plot_sweep(ax, values, curves, parameter, f"{ch} at {where} of the step", thr,
                           unit if ch in metric_channels else "")
        for x in sweep_counts["original optima"]["trend_jumps"]:
            ax.axvline(x, color="0.3", lw=0.8, ls=":")
        ax.set_title(", ".join(f"{k} = {v:g}" for k, v in sweep_at.items()) or "the other parameters at the centre",
                     fontsize="small")
        fig.savefig(out / "fig_continuity.png", dpi=110)
        sweep_info = {"parameter": parameter, "range": [float(values[0]), float(values[-1])], "n": int(n_sweep),
                      "at": sweep_at, "folder": prefix, "channel": ch, "sample": int(at), "threshold": thr,
                      "counts": sweep_counts}

    # the map over two task parameters (optional: n^2 original and n^2 guided solves)
    map_info = None
    if map_params is not None:
        px, py = map_params
        rows, cols, grid = _grid(ctx, px, py, int(map_grid))
        map_prefix = _set_prefix(rd, f"map_{px}_{py}_{map_grid}x{map_grid}", grid)
        map_fields = _fields(ctx, map_prefix, grid, nets, last_name, key)
        map_info = {**_map_section(px, py, int(map_grid), map_fields, rows, cols, metric_idx, thr),
                    "folder": map_prefix}
        mch = channels[0]
        mci, mat = problem.state_names.index(mch), int(round(PHASE * (problem.L_T - 1)))
        _map_figure(out / "fig_map2d.png", map_info, map_fields, mci, mat,
                    f"{mch} at {PHASE:.0%} of the trajectory" + (f" [{unit}]" if mch in metric_channels else ""))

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
          "or not); failing checks by count.", "", _markdown_feasibility(feas_rows, unit), ""]
    seed_rows = _seed_comparisons(runs, last_name)
    if seed_rows:
        md += ["## Comparisons across seeds", "",
               f"{last_name} minus each other model on the same test tasks, per run (seed), then averaged over the "
               f"{len(runs)} runs; the interval is a two-level bootstrap (runs drawn with replacement, then each "
               "run's tasks), so it includes the spread between seeds, not only the task sample of one network "
               "(`metrics.seed_paired_ci`; failed guided solves left out of both). Negative: the last model's "
               "errors are smaller.", "", _markdown_seed_comparisons(seed_rows, unit), ""]
    md += ["## Figures", "", "![trajectories](fig_trajectories.png)", ""]
    if sweep_info is None:
        md += ["No continuity sweep (n_sweep = 0).", ""]
    else:
        md += [
          "![continuity](fig_continuity.png)", "",
          f"Jumps (adjacent differences > {thr} {unit} and > 5x the median one) along {parameter} ({n_sweep} values): "
          + ", ".join(f"{k}: {v}" for k, v in jumps.items()), "",
          f"The sweep {parameter} in [{values[0]:g}, {values[-1]:g}] ("
          + (", ".join(f"{k} = {v:g}" for k, v in sweep_info["at"].items()) or "the others at the centre")
          + f"; solves in evaluation/{prefix}_*), every trajectory's norm-inf difference to its neighbour over "
          f"{', '.join(result['error_channels'])} and every sample (gtl_pipeline/plotting/jumps.py; jumps by the "
          "trend rule: a difference its neighbouring pairs do not explain):", "",
          _markdown_sweep(sweep_counts, thr, unit), ""]
    if map_info is not None:
        px, py = map_info["parameters"]
        md += [f"## Map of jumps over {px} x {py}", "",
               f"{map_grid} x {map_grid} tasks over the test split's ranges of {px} (rows) and {py} (columns), the "
               f"other parameters at the centre (solves in evaluation/{map_info['folder']}_*); adjacent pairs of "
               f"cells with a value, their norm-inf difference over {', '.join(result['error_channels'])} and every "
               f"sample; jumps: above {thr:g} {unit} and not explained by the trend of their grid line; unresolved: "
               "above it with no neighbouring pair on the line. Infeasible and failed cells have no value (not "
               "interpolated).", "", _markdown_map(map_info, unit), "", "![map](fig_map2d.png)", ""]
    md += ["![errors](fig_errors.png)", "", "![training](fig_training.png)", ""]
    path = out / "report.md"
    atomic_write_bytes(path, "\n".join(md).encode())
    atomic_write_bytes(out / "report.json", json.dumps({"table": _table(runs), "feasibility": feas_rows, "jumps": jumps,
                                                       "sweep": sweep_info, "map": map_info,
                                                        "seed_comparisons": seed_rows},
                                                       default=float).encode())
    return path
