"""Held-out evaluation of every iteration's network, with a data-size control.

For each model the test tasks' predictions are compared (norm-inf over the problem's error
channels) with (a) the original optimum of the task and (b) the guided solution warm-started from
the prediction: the closest feasible trajectory to it, so (b) measures how far the prediction is
from being feasible. The control separates the GTL effect from data size: a Regression trained
from scratch on original optima of as many tasks as GTL-0 has seen. Differences between methods
come with a paired bootstrap confidence interval over the test tasks.

Feasibility is measured on its own, per model:

- raw: the fraction of predictions that pass the problem's validator at each of its levels
  ('executable' = every check at the strict tolerances, plus the validator's own `levels`), and
  the failing checks by count;
- repaired: each prediction is the start of `evaluation.repair_iterations` iterations of the
  ORIGINAL NLP (start='repair', workers/solve_shard.py); the point the solver returns (converged
  or not: a budget that runs out leaves the last iterate) is validated like a prediction (X and T,
  the same checks, so raw and repaired compare like for like). Reported: pass fraction per level,
  failing checks, converged fraction (outcome != 'failed'), median iterations and the distance
  moved (norm-inf over the metric channels between the repaired X and the prediction). Not done
  for the data-side baselines.

"vs guided" mixes two pulls, the warm start from the prediction and the penalty towards it. For
the last iteration's model two control solve sets separate them: 'rho0_warm' (rho = 0, the
original NLP started from the prediction: the start point alone) and 'guided_cold' (rho =
gtl.rho from the cold guess: the penalty alone), each scored like "vs guided".

Failed solves: against a reference the model's own solve produced (guided and both controls), a
failed solve is an error of +inf, never a dropped row. A row's `n` counts every task that has a
reference and `failed` the +inf ones; fractions above a threshold count a failure as above it;
median and percentiles are order statistics over all n (+inf once the failures reach that rank);
`mean` is +inf when any solve failed (`mean_solved`: the mean over the others); `mode` is that of
the finite errors. A failed ORIGINAL solve is a missing reference (NaN, left out, counted in
`original_failed`), not a failure of the model. The paired bootstrap compares tasks where both
errors are finite and says how many failures it left out.

Everything solved here lands in RUN_DIR/evaluation/ as ordinary shards, so a re-run only computes
what is missing.
"""
from __future__ import annotations

import dataclasses
import io
import json
import math

import numpy as np

from gtl_pipeline.checks import check_int
from gtl_pipeline.metrics import format_table, norm_inf_error, paired_bootstrap_ci, summarize_errors, threshold_key
from orchestrator.errors import StageError
from orchestrator.run import Run, open_run
from orchestrator.sampling import EVALUATION_ITERATION, VALIDATION_ITERATION, central, sample_tasks
from orchestrator.solve import solve_stage
from orchestrator.tasks import TaskSet, write_tasks
from orchestrator.train import fit_network, fit_targets
from orchestrator.validate import validate_predictions
from storage import value_counts
from storage.atomic import atomic_write_bytes, sha256_file
from storage.checkpoints import seal_checkpoint

EV = EVALUATION_ITERATION


# split -> (seed, iteration number of its shards, prefix of its folders and result files)
SPLITS = {"test": lambda ev: (ev.seed, EV, ""),
          "validation": lambda ev: (ev.validation_seed, VALIDATION_ITERATION, "validation_")}


@dataclasses.dataclass(frozen=True)
class _SetRun(Run):
    """The context of one evaluation solve set whose task shards carry `repair_iterations`
    (storage.ShardMeta: the worker solves the original NLP once from Z on that budget)."""

    repair_iterations: int = 0

    def meta(self, iteration: int, rho: float = 0.0, keep_iterates: bool = False):
        return dataclasses.replace(super().meta(iteration, rho, keep_iterates), repair_iterations=self.repair_iterations)


def _set_context(ctx: Run, repair_iterations: int = 0, warm_from_targets: bool | None = None) -> Run:
    """The run as one evaluation set solves it: a new Run (dataclasses.replace), never a re-parse."""
    if not repair_iterations and warm_from_targets is None:
        return ctx
    cfg = ctx.cfg
    if warm_from_targets is not None and warm_from_targets != cfg.gtl.warm_start_from_targets:
        cfg = dataclasses.replace(cfg, gtl=dataclasses.replace(cfg.gtl, warm_start_from_targets=warm_from_targets))
    fields = {f.name: getattr(ctx, f.name) for f in dataclasses.fields(Run)}
    return _SetRun(**{**fields, "cfg": cfg}, repair_iterations=repair_iterations)


def solve_set(ctx: Run, name: str, tasks: TaskSet, it: int, Z_X=None, Z_T=None, rho=0.0,
              repair_iterations: int = 0, warm_from_targets: bool | None = None):
    """Task shards + solutions under evaluation/<name>/ (idempotent), sorted by task id; `it` is
    the iteration number the shards are recorded under (EV for test tasks). `repair_iterations`
    (with Z): one solve of the original NLP from Z, at most that many iterations (-1: the solver's
    own budget) instead of the start ladder; `warm_from_targets`: False starts guided solves from
    the cold guess (None: the run's gtl.warm_start_from_targets). The folder name must say both,
    since a finished shard is reused by name."""
    ctx = _set_context(ctx, repair_iterations, warm_from_targets)
    folder = ctx.rd.evaluation_shards(name, "tasks", it)
    out = ctx.rd.evaluation_shards(name, "trajectories", it)
    shards = write_tasks(ctx, folder, tasks, it, Z_X=Z_X, Z_T=Z_T, rho=rho)
    solve_stage(ctx, it, shards, out=out, desc=f"eval {name}")
    batch = out.read_trajectories()
    return batch.select(np.argsort(batch.task_id))


def _training_steps(ctx: Run, method, k: int) -> int:
    """Gradient steps W^k has received in all: its own and those of the networks it started from."""
    total, j = 0, k
    while j is not None:
        info = json.loads(ctx.rd.training_path(j).read_text()) if ctx.rd.training_path(j).exists() else {}
        total += int(info.get("steps_run") or 0)
        j = method.init_from(j)
    return total


def _control_model(ctx: Run, k_max: int, steps: int = 0, validation=None):
    """Regression on original optima of the (k_max+1) * N tasks that GTL-0 saw up to iteration k_max,
    trained for `steps` gradient steps (the cumulative budget of W^{k_max}: equal data AND equal training;
    0 = the config's budget). `validation`: the method's model-selection set, so both are selected alike."""
    rd, cfg = ctx.rd, ctx.cfg
    path = rd.control_checkpoint_path(k_max, steps)
    parts = [rd.shards_of(0, "trajectories").read_trajectories()]
    for k in range(1, k_max + 1):  # the fresh tasks of iteration k (GTL-0's, Regression's), solved originally
        parts.append(solve_set(ctx, f"control_originals_iter_{k:03d}", ctx.method.fresh_tasks(ctx, k), EV))
    n_seen = sum(len(p) for p in parts)  # tasks seen, as GTL-0 counts them (failed solves included)
    if path.exists():
        return path, n_seen
    tau, X, T, _ = fit_targets(parts)
    training = dataclasses.replace(cfg.training, steps=steps) if steps else cfg.training
    fit_network(ctx, tau, X, T, path, {"control_upto": k_max, "n_tasks": n_seen, "steps": steps},
                training=training, validation=validation)
    seal_checkpoint(path)  # not recorded in the manifest: its own digest vouches for it (storage/checkpoints.py)
    return path, n_seen


def _quantile(sorted_e: np.ndarray, q: float) -> float:
    """numpy's linear percentile over sorted errors that may end in +inf (failed solves): +inf as
    soon as the interpolation reaches one (numpy would give NaN where the weight is 0)."""
    h = (len(sorted_e) - 1) * q
    lo, hi = math.floor(h), math.ceil(h)
    a, b = float(sorted_e[lo]), float(sorted_e[hi])
    if math.isinf(a) or (math.isinf(b) and h > lo):
        return math.inf
    return a if hi == lo else a + (b - a) * (h - lo)


def summarize_with_failures(errors, thresholds) -> dict:
    """`summarize_errors` in which +inf is a failed solve, counted, not dropped (module docstring):
    `n` = tasks with a reference (NaN: none), `failed` = the +inf ones, fractions above thresholds
    and order statistics over all n, `mean` +inf when any failed (`mean_solved` without them)."""
    e = np.asarray(errors, dtype=float).reshape(-1)
    e = e[~np.isnan(e)]
    finite = np.isfinite(e)
    s = summarize_errors(e[finite], thresholds)
    s.pop("n_nonfinite", None)
    n_failed = int((~finite).sum())
    s.update(n=int(e.size), failed=n_failed, mean_solved=s["mean"])
    if n_failed:
        srt = np.sort(e)
        s.update(mean=math.inf, median=_quantile(srt, 0.5), p90=_quantile(srt, 0.9), p95=_quantile(srt, 0.95),
                 max=math.inf)
        for thr in thresholds:
            s[threshold_key(thr)] = float(np.mean(e > thr))
    return s


def _mean_with_failures(e) -> float:
    """Mean over the tasks with a reference, +inf when any failed (the rule of the error rows)."""
    e = np.asarray(e, float)
    e = e[~np.isnan(e)]
    return float(e.mean()) if e.size else math.nan


def _errors_vs(Z_X, Z_T, ref, ch, failed_is_inf: bool) -> tuple[np.ndarray, np.ndarray]:
    """Norm-inf error of the predictions against the solutions `ref` (sorted like the tasks) and the
    error on T; a failed reference solve is +inf (the model's own solve) or NaN (no reference)."""
    ok = ref.converged
    bad = math.inf if failed_is_inf else math.nan
    return (np.where(ok, norm_inf_error(Z_X, ref.X, ch), bad), np.where(ok, np.abs(Z_T - ref.T), bad))


def _feasibility_entry(feas: dict) -> dict:
    return {"pass_fraction": feas["pass_fraction"], "failed_checks": feas["failed_checks"],
            "levels": feas.get("levels", {})}


def _level_columns(prefix: str, levels: dict | None) -> dict:
    """{prefix_<level>: fraction} for every validator level ('executable' first)."""
    return {f"{prefix}_{lv}": frac for lv, frac in (levels or {}).items()}


def _repair_summary(ctx: Run, tau, Z_X, repaired, ch, budget: int) -> dict:
    """What a `budget`-iteration repair of each prediction gives (module docstring)."""
    feas = validate_predictions(ctx.bundle, ctx.problem, tau, repaired.X, repaired.T, ctx.cfg.problem)
    converged = repaired.converged
    iters = repaired.iterations[repaired.iterations >= 0]  # -1: the solver raised (no iterate)
    moved = norm_inf_error(repaired.X, Z_X, ch)  # NaN where the solver raised
    fin = moved[np.isfinite(moved)]
    return {"budget": int(budget), "n": int(len(repaired)), "checked": feas["checked"],
            "pass_fraction": feas["pass_fraction"], "levels": feas.get("levels", {}),
            "failed_checks": feas["failed_checks"], "converged_fraction": float(converged.mean()),
            "n_raised": int((repaired.iterations < 0).sum()),
            "iterations_median": float(np.median(iters)) if iters.size else math.nan,
            "moved_median": float(np.median(fin)) if fin.size else math.nan,
            "moved_max": float(np.max(fin)) if fin.size else math.nan}


def _baseline_rows(ctx: Run, tau, originals, ch, rows, errors, feasibility) -> list[str]:
    """Baselines (gtl_pipeline/baselines.py: kNN, polynomial ridge, per side of the bundle's switch
    parameter) fitted on iteration 0's original optima, parameters chosen on a split of those; scored
    against the original optima only (no guided solves, no repairs). Appends to rows/errors/feasibility."""
    from gtl_pipeline.baselines import fit_baselines

    cfg, problem, bundle, ev = ctx.cfg, ctx.problem, ctx.bundle, ctx.cfg.evaluation
    b_tau, b_X, b_T, _ = fit_targets([ctx.rd.shards_of(0, "trajectories").read_trajectories()])
    if len(b_tau) < 3:
        return []
    fits = fit_baselines(b_tau, b_X, b_T, ch, split_index=bundle.switch_index(problem),
                         val_fraction=max(cfg.training.val_fraction, 0.1), seed=cfg.training.seed,
                         statistic=cfg.training.select_statistic)
    names = []
    for f in fits:
        name = f"baseline_{f.name}"
        Z_X, Z_T = f.model.predict(tau)
        e, eT = _errors_vs(Z_X, Z_T, originals, ch, failed_is_inf=False)
        nan = np.full_like(e, np.nan)
        errors[name] = {"vs_original": e, "vs_guided": nan, "T_vs_original": eT, "T_vs_guided": nan}
        feas = validate_predictions(bundle, problem, tau, Z_X, Z_T, cfg.problem)
        feasibility[name] = _feasibility_entry(feas)
        rows.append({"model": name, "iteration": None, "vs": "original",
                     **summarize_with_failures(e, ev.thresholds), "T_mean_abs": _mean_with_failures(eT),
                     "prediction_feasible": feas["pass_fraction"],
                     "prediction_dynamic": feas.get("levels", {}).get("dynamic"),
                     **_level_columns("prediction", feas.get("levels")), "baseline_params": f.params,
                     "baseline_val_metric": f.val_metric})
        names.append(name)
    return names


# Controls of "vs guided" (last iteration's model): (reference key: errors `vs_<key>`, rows' `vs`; meaning)
CONTROLS = (("rho0_warm", "rho = 0 (original NLP) from the prediction: the start point's pull alone"),
            ("guided_cold", "rho = gtl.rho from the cold guess: the penalty's pull alone"))


def adopt_originals(ctx: Run, source_run, name: str, tasks: TaskSet, it: int) -> int:
    """Copy the original optima of evaluation set `name` from another run instead of re-solving
    them; refused unless that run has the same problem config and the very same tasks."""
    src = open_run(source_run, show_progress=False, solves=False, create=False)
    if src.cfg.problem != ctx.cfg.problem:
        raise StageError(f"--originals-from {src.rd.root}: its problem config differs from this run's")
    src_tasks = src.rd.evaluation_shards(name, "tasks", it)
    found = [b for _, b in src_tasks.read_tasks()]
    ids = np.concatenate([b.task_id for b in found]) if found else np.zeros(0, int)
    tau = np.concatenate([b.tau for b in found]) if found else np.zeros((0, tasks.tau.shape[1]))
    if not (np.array_equal(ids, tasks.task_ids) and np.array_equal(tau, tasks.tau)):
        raise StageError(f"--originals-from {src.rd.root}: its {name!r} tasks are not this run's "
                         "(evaluation seed, n_tasks or central_fraction differ)")
    n = ctx.rd.evaluation_shards(name, "tasks", it).adopt(src_tasks)
    return n + ctx.rd.evaluation_shards(name, "trajectories", it).adopt(src.rd.evaluation_shards(name, "trajectories", it))


def evaluate_run(run_dir, control: bool = True, show_progress: bool = True, split: str = "test",
                 originals_from=None, repair_iterations: int | None = None) -> dict:
    """Errors of every iteration's network on held-out tasks: `split` 'test' (evaluation.seed, for
    reporting only) or 'validation' (evaluation.validation_seed, for every choice of settings).
    `originals_from`: another run (same problem, same split) whose original optima are copied
    instead of re-solved. `repair_iterations`: the repair budget (None: evaluation.repair_iterations;
    each budget has its own solve folders, so several coexist)."""
    from gtl_pipeline.training import load_checkpoint

    ctx = run_dir if isinstance(run_dir, Run) else open_run(run_dir, show_progress=show_progress, create=False)
    rd, cfg, problem, bundle, method = ctx.rd, ctx.cfg, ctx.problem, ctx.bundle, ctx.method
    rho = method.guidance_rho  # one source of rho: the method's
    ev = cfg.evaluation
    iterations = rd.completed_iterations()
    if not iterations:
        raise RuntimeError(f"{rd.root}: no completed iteration to evaluate")
    if split not in SPLITS:
        raise ValueError(f"split must be one of {sorted(SPLITS)}, got {split!r}")
    seed, it, prefix = SPLITS[split](ev)
    space = central(problem.task_space, ev.central_fraction)
    test = TaskSet(*sample_tasks(space, ev.n_tasks, seed, it))
    tau = test.tau
    if originals_from is not None:
        adopt_originals(ctx, originals_from, f"{prefix}originals", test, it)
    originals = solve_set(ctx, f"{prefix}originals", test, it)
    models = [(method.label(k), rd.checkpoint(k), k) for k in iterations]
    if control and iterations[-1] > 0 and method.guided(iterations[-1]):
        path, n_seen = _control_model(ctx, iterations[-1], _training_steps(ctx, method, iterations[-1]),
                                      validation=method.validation_set(ctx))
        models.append((f"regression_control_{n_seen}tasks", path, None))
    ch = bundle.error_indices(problem)
    ok_orig = originals.converged
    K = ev.repair_iterations if repair_iterations is None else check_int("repair_iterations", repair_iterations, 0)
    last = models[len(iterations) - 1][0]

    rows, control_rows, errors, feasibility, repaired_feas = [], [], {}, {}, {}
    for name, path, k in models:
        Z_X, Z_T = load_checkpoint(path)[0].predict(tau)
        # The folder is keyed by the checkpoint's checksum: a retrained network gets fresh guided
        # solves instead of silently reusing those of its predecessor.
        key = sha256_file(path)[:10]
        guided = solve_set(ctx, f"{prefix}guided_{name}_{key}", test, it, Z_X=Z_X, Z_T=Z_T, rho=rho)
        ok_g = guided.converged
        e_orig, eT_orig = _errors_vs(Z_X, Z_T, originals, ch, failed_is_inf=False)
        e_guided, eT_guided = _errors_vs(Z_X, Z_T, guided, ch, failed_is_inf=True)
        errors[name] = {"vs_original": e_orig, "vs_guided": e_guided, "T_vs_original": eT_orig,
                        "T_vs_guided": eT_guided}
        cost_ratio = guided.cost[ok_g & ok_orig] / originals.cost[ok_g & ok_orig]
        # Is the prediction itself physically feasible? (independent re-check, when the problem has one)
        feas = validate_predictions(bundle, problem, tau, Z_X, Z_T, cfg.problem)
        feasibility[name] = _feasibility_entry(feas)
        feas_cols = {"prediction_feasible": feas["pass_fraction"],
                     "prediction_dynamic": feas.get("levels", {}).get("dynamic"),
                     **_level_columns("prediction", feas.get("levels"))}
        if K:  # a few iterations of the original NLP from the prediction, then the validator
            repaired = solve_set(ctx, f"{prefix}repair{K}_{name}_{key}", test, it, Z_X=Z_X, Z_T=Z_T,
                                 repair_iterations=K)
            rep = repaired_feas[name] = _repair_summary(ctx, tau, Z_X, repaired, ch, K)
            feas_cols.update({"repaired_feasible": rep["pass_fraction"], **_level_columns("repaired", rep["levels"]),
                              "repair_converged": rep["converged_fraction"],
                              "repair_iterations_median": rep["iterations_median"],
                              "repair_moved_median": rep["moved_median"]})
        for ref, e in (("original", e_orig), ("guided", e_guided)):
            rows.append({"model": name, "iteration": k, "vs": ref, **summarize_with_failures(e, ev.thresholds),
                         "T_mean_abs": _mean_with_failures(errors[name][f"T_vs_{ref}"]), **feas_cols})
        rows[-1]["guided_cost_over_optimal_median"] = float(np.median(cost_ratio)) if cost_ratio.size else float("nan")
        rows[-1]["guided_failed"] = int((~ok_g).sum())
        rows[-1]["starts"] = value_counts(guided.start)
        if name != last:
            continue
        # the controls of "vs guided": each from its own solves
        for ref, _ in CONTROLS:
            if ref == "rho0_warm":
                sols = solve_set(ctx, f"{prefix}control_rho0_warm_{name}_{key}", test, it, Z_X=Z_X, Z_T=Z_T,
                                 repair_iterations=-1)
            else:
                sols = solve_set(ctx, f"{prefix}control_guided_cold_{name}_{key}", test, it, Z_X=Z_X, Z_T=Z_T,
                                 rho=rho, warm_from_targets=False)
            e, eT = _errors_vs(Z_X, Z_T, sols, ch, failed_is_inf=True)
            errors[name][f"vs_{ref}"], errors[name][f"T_vs_{ref}"] = e, eT
            control_rows.append({"model": name, "iteration": k, "vs": ref, **summarize_with_failures(e, ev.thresholds),
                                 "T_mean_abs": _mean_with_failures(eT), "starts": value_counts(sols.start),
                                 "rho": 0.0 if ref == "rho0_warm" else rho})
    baselines = _baseline_rows(ctx, tau, originals, ch, rows, errors, feasibility)
    comparisons = []
    for other in [m[0] for m in models if m[0] != last] + baselines:
        for ref in ("vs_original", "vs_guided"):
            a, b = errors[last][ref], errors[other][ref]
            both = np.isfinite(a) & np.isfinite(b)
            if not both.any():  # baselines have no guided solves
                continue
            failed = int(((np.isinf(a) | np.isinf(b)) & ~np.isnan(a) & ~np.isnan(b)).sum())
            for stat in ("mean", "median"):
                ci = paired_bootstrap_ci(a[both], b[both], statistic=stat, n_boot=ev.n_boot, seed=ev.seed)
                comparisons.append({"a": last, "b": other, "errors": ref, "statistic": stat,
                                    **{k: float(v) for k, v in ci.items()}, "n": int(both.sum()),
                                    "n_failed_left_out": failed})
    result = {"run_dir": str(rd.root), "problem": problem.name, "method": method.name, "split": split,
              "seed": int(seed), "central_fraction": ev.central_fraction, "n_test": int(ev.n_tasks),
              "error_channels": bundle.error_channel_names(problem), "error_unit": bundle.metric.unit,
              "rho": rho, "original_failed": int((~ok_orig).sum()), "rows": rows,
              "guided_controls": control_rows, "guided_controls_meaning": dict(CONTROLS), "comparisons": comparisons,
              "prediction_feasibility": feasibility,
              "repair_iterations": int(K), "repaired_feasibility": repaired_feas,
              "models": {name: (None if k is None else int(k)) for name, _, k in models},
              "baselines": baselines}
    out = rd.evaluation_file("results", prefix)
    atomic_write_bytes(out, json.dumps(result, indent=1, default=float).encode())
    buf = io.BytesIO()
    np.savez(buf, **{f"{m}__{r}": v for m, d in errors.items() for r, v in d.items()})
    atomic_write_bytes(rd.evaluation_file("errors", prefix), buf.getvalue())
    return result


def evaluation_figure(run_dir, n_examples: int = 3):
    """The run's evaluation figure (plotting.run_figures) from what `gtl evaluate` stored."""
    from gtl_pipeline.plotting.run_figures import evaluation_figure as draw
    from gtl_pipeline.training import load_checkpoint

    ctx = run_dir if isinstance(run_dir, Run) else open_run(run_dir, show_progress=False, solves=False, create=False)
    rd, problem, bundle = ctx.rd, ctx.problem, ctx.bundle
    errors_path, results_path = rd.evaluation_file("errors"), rd.evaluation_file("results")
    if not errors_path.exists() or not results_path.exists():
        raise FileNotFoundError(f"{errors_path}: run `gtl evaluate --run-dir {rd.root}` first")
    npz = np.load(errors_path)
    models = list(dict.fromkeys(k.split("__")[0] for k in npz.files))
    errors = {m: {"vs_original": npz[f"{m}__vs_original"], "vs_guided": npz[f"{m}__vs_guided"]} for m in models}
    originals = rd.evaluation_shards("originals", "trajectories", EV).read_trajectories()
    originals = originals.select(np.argsort(originals.task_id))
    ch = bundle.error_indices(problem)[0]
    picks = np.linspace(0, len(originals) - 1, n_examples).astype(int)
    iters = json.loads(results_path.read_text()).get("models", {})
    trained = [(m, k) for m, k in iters.items() if k is not None]
    nets = dict([trained[0], trained[-1]]) if trained else {}
    preds = {name: load_checkpoint(rd.checkpoint(k))[0].predict(originals.tau[picks]) for name, k in nets.items()}
    examples = []
    for j, i in enumerate(picks):
        examples.append({"t": np.linspace(0, originals.T[i], problem.L_T), "x": originals.X[i, :, ch],
                         "predictions": {name: (np.linspace(0, T[j], problem.L_T), X[j, :, ch])
                                         for name, (X, T) in preds.items()}})
    return draw(errors, examples, threshold=ctx.cfg.evaluation.thresholds[0], unit=bundle.metric.unit,
                channel_name=problem.state_names[ch], title=f"{problem.name}: {rd.root.name}")


def _pct(x) -> str | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}%"


def _checks(counts: dict | None) -> str:
    return ", ".join(f"{k} {v}" for k, v in (counts or {}).items()) or "-"


def headline_rows(result: dict) -> list[dict]:
    """One row per model: error vs the original optima, then raw and repaired feasibility per level."""
    thr = [k for k in result["rows"][0] if k.startswith("frac_above_")][:1]
    raw, rep = result.get("prediction_feasibility", {}), result.get("repaired_feasibility", {})
    out = []
    for r in result["rows"]:
        if r["vs"] != "original":
            continue
        m = r["model"]
        row = {"model": m, "n": r["n"], "vs original: median": r["median"], "mean": r["mean"],
               **{f"> {k[len('frac_above_'):]}": _pct(r[k]) for k in thr}}
        row.update({f"raw {lv}": _pct(f) for lv, f in (raw.get(m, {}).get("levels") or {}).items()})
        if m in rep:
            row.update({f"repaired {lv}": _pct(f) for lv, f in (rep[m].get("levels") or {}).items()})
            row.update({"repair converged": _pct(rep[m]["converged_fraction"]),
                        "repair iters": rep[m]["iterations_median"], "moved": rep[m]["moved_median"]})
        out.append(row)
    return out


def format_evaluation(result: dict) -> str:
    thr = [k for k in result["rows"][0] if k.startswith("frac_above_")]
    K = result.get("repair_iterations")
    head = headline_rows(result)
    cols = list(dict.fromkeys(k for r in head for k in r))
    lines = [f"problem {result['problem']}, {result['n_test']} {result.get('split', 'test')} tasks, norm-inf error on "
             f"{', '.join(result['error_channels'])} [{result.get('error_unit', '')}], rho = {result['rho']}", "",
             "per model: error vs the original optima; fraction of raw predictions passing each validator level"
             + (f"; after a repair of <= {K} iterations of the original NLP from the prediction (converged "
                f"fraction, median iterations, distance moved)" if K else " (repair: evaluation.repair_iterations = 0)"),
             format_table(head, cols), ""]
    rows = []
    controls = {}
    for c in result.get("guided_controls", []):
        controls.setdefault(c["model"], []).append(c)
    for r in result["rows"]:
        rows.append(r)
        if r["vs"] == "guided":
            rows += controls.get(r["model"], [])
    err_cols = ["model", "vs", "n", "failed", "mean", "median", "mode", "p95", *thr, "T_mean_abs"]
    lines += ["errors per reference (failed solves: +inf, counted in `failed`, mean +inf when any failed; "
              "controls of vs guided: rho0_warm = rho 0 from the prediction, guided_cold = rho from the cold guess):",
              format_table(rows, err_cols), "", "failing checks by count (raw predictions | repaired):"]
    rep = result.get("repaired_feasibility", {})
    for m, v in result.get("prediction_feasibility", {}).items():
        extra = f" | {_checks(rep[m]['failed_checks'])}" if m in rep else ""
        lines.append(f"  {m}: {_checks(v.get('failed_checks'))}{extra}")
    lines += ["", "paired bootstrap (a - b, 95% CI, tasks where both errors are finite):"]
    for c in result["comparisons"]:
        left = f", {c['n_failed_left_out']} failed left out" if c.get("n_failed_left_out") else ""
        lines.append(f"  {c['statistic']:>6} {c['errors']:<12} {c['a']} - {c['b']}: {c['diff']:+.4g} "
                     f"[{c['low']:+.4g}, {c['high']:+.4g}] (n={c['n']}{left})")
    return "\n".join(lines)
