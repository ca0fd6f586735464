"""Held-out evaluation of every iteration's network, with a data-size control.

For each model the test tasks' predictions are compared (norm-inf over the problem's error
channels) with (a) the original optimum of the task and (b) the guided solution warm-started from
the prediction: the closest feasible trajectory to it, so (b) measures how far the prediction is
from being feasible. The control separates the GTL effect from data size: a Regression trained
from scratch on original optima of as many tasks as GTL-0 has seen. Differences between methods
come with a paired bootstrap confidence interval over the test tasks.

Everything solved here lands in RUN_DIR/evaluation/ as ordinary shards, so a re-run only computes
what is missing.
"""
from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from gtl_pipeline.metrics import format_table, norm_inf_error, paired_bootstrap_ci, summarize_errors
from orchestrator.methods import get_method
from orchestrator.sampling import EVALUATION_ITERATION, VALIDATION_ITERATION, central, sample_tasks
from orchestrator.stages import (Context, StageError, TaskSet, fit_targets, open_run, set_torch_threads, solve_stage,
                                 training_norm, write_tasks)
from orchestrator.validate import validate_predictions
from storage.atomic import atomic_write_bytes, sha256_file
from storage.checkpoints import seal_checkpoint

EV = EVALUATION_ITERATION


# split -> (seed, iteration number of its shards, prefix of its folders and result files)
SPLITS = {"test": lambda ev: (ev.seed, EV, ""),
          "validation": lambda ev: (ev.validation_seed, VALIDATION_ITERATION, "validation_")}


def solve_set(ctx: Context, name: str, tasks: TaskSet, it: int, Z_X=None, Z_T=None, rho=0.0):
    """Task shards + solutions under evaluation/<name>/ (idempotent), sorted by task id; `it` is
    the iteration number the shards are recorded under (EV for test tasks)."""
    folder = ctx.rd.evaluation_shards(name, "tasks", it)
    out = ctx.rd.evaluation_shards(name, "trajectories", it)
    shards = write_tasks(ctx, folder, tasks, it, Z_X=Z_X, Z_T=Z_T, rho=rho)
    solve_stage(ctx, it, shards, out=out, desc=f"eval {name}")
    batch = out.read_trajectories()
    return batch.select(np.argsort(batch.task_id))


def _training_steps(ctx: Context, method, k: int) -> int:
    """Gradient steps W^k has received in all: its own and those of the networks it started from."""
    total, j = 0, k
    while j is not None:
        info = json.loads(ctx.rd.training_path(j).read_text()) if ctx.rd.training_path(j).exists() else {}
        total += int(info.get("steps_run") or 0)
        j = method.init_from(j)
    return total


def _control_model(ctx: Context, k_max: int, steps: int = 0, validation=None):
    """Regression on original optima of the (k_max+1) * N tasks that GTL-0 saw up to iteration k_max,
    trained for `steps` gradient steps (the cumulative budget of W^{k_max}: equal data AND equal training;
    0 = the config's budget). `validation`: the method's model-selection set, so both are selected alike."""
    import dataclasses

    from gtl_pipeline.training import save_checkpoint, train

    rd, cfg, problem = ctx.rd, ctx.cfg, ctx.problem
    path = rd.control_checkpoint_path(k_max, steps)
    parts = [rd.shards_of(0, "trajectories").read_trajectories()]
    for k in range(1, k_max + 1):
        tasks = TaskSet(*sample_tasks(problem.task_space, cfg.gtl.n_tasks, cfg.gtl.seed, k))
        parts.append(solve_set(ctx, f"control_originals_iter_{k:03d}", tasks, EV))
    n_seen = sum(len(p) for p in parts)  # tasks seen, as GTL-0 counts them (failed solves included)
    if path.exists():
        return path, n_seen
    tau, X, T, _ = fit_targets(parts)
    set_torch_threads(cfg)
    training = dataclasses.replace(cfg.training, steps=steps) if steps else cfg.training
    res = train(tau, X, T, training, cfg.network, validation=validation, **training_norm(ctx))
    save_checkpoint(path, res.net, {"problem": problem.name, "control_upto": k_max, "n_tasks": n_seen, "steps": steps,
                                    "param_names": problem.task_space.names, "state_names": problem.state_names})
    seal_checkpoint(path)  # not recorded in the manifest: its own digest vouches for it (storage/checkpoints.py)
    return path, n_seen


def _baseline_rows(ctx: Context, tau, originals, ok_orig, ch, rows, errors, feasibility) -> list[str]:
    """Baselines (gtl_pipeline/baselines.py: kNN, polynomial ridge, per side of the bundle's switch
    parameter) fitted on iteration 0's original optima, parameters chosen on a split of those; scored
    against the original optima only (no guided solves). Appends to rows/errors/feasibility."""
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
        e = np.where(ok_orig, norm_inf_error(Z_X, originals.X, ch), np.nan)
        nan = np.full_like(e, np.nan)
        errors[name] = {"vs_original": e, "vs_guided": nan,
                        "T_vs_original": np.where(ok_orig, np.abs(Z_T - originals.T), np.nan), "T_vs_guided": nan}
        feas = validate_predictions(bundle, problem, tau, Z_X, Z_T, cfg.problem)
        feasibility[name] = {"pass_fraction": feas["pass_fraction"], "failed_checks": feas["failed_checks"],
                             "levels": feas.get("levels", {})}
        rows.append({"model": name, "iteration": None, "vs": "original",
                     **summarize_errors(e[np.isfinite(e)], ev.thresholds),
                     "T_mean_abs": float(np.nanmean(errors[name]["T_vs_original"])),
                     "prediction_feasible": feas["pass_fraction"], "baseline_params": f.params,
                     "baseline_val_metric": f.val_metric})
        names.append(name)
    return names


def adopt_originals(ctx: Context, source_run, name: str, tasks: TaskSet, it: int) -> int:
    """Copy the original optima of evaluation set `name` from another run instead of re-solving
    them; refused unless that run has the same problem config and the very same tasks."""
    src = open_run(source_run, show_progress=False)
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
                 originals_from=None) -> dict:
    """Errors of every iteration's network on held-out tasks: `split` 'test' (evaluation.seed, for
    reporting only) or 'validation' (evaluation.validation_seed, for every choice of settings).
    `originals_from`: another run (same problem, same split) whose original optima are copied
    instead of re-solved."""
    from gtl_pipeline.training import load_checkpoint

    ctx = open_run(run_dir, show_progress=show_progress)
    rd, cfg, problem, bundle = ctx.rd, ctx.cfg, ctx.problem, ctx.bundle
    method = get_method(cfg)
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
    ok_orig = originals.outcome != "failed"

    rows, errors, feasibility = [], {}, {}
    for name, path, k in models:
        Z_X, Z_T = load_checkpoint(path)[0].predict(tau)
        # The folder is keyed by the checkpoint's checksum: a retrained network gets fresh guided
        # solves instead of silently reusing those of its predecessor.
        key = sha256_file(path)[:10]
        guided = solve_set(ctx, f"{prefix}guided_{name}_{key}", test, it, Z_X=Z_X, Z_T=Z_T, rho=cfg.gtl.rho)
        ok_g = guided.outcome != "failed"
        e_orig = np.where(ok_orig, norm_inf_error(Z_X, originals.X, ch), np.nan)
        e_guided = np.where(ok_g, norm_inf_error(Z_X, guided.X, ch), np.nan)
        errors[name] = {"vs_original": e_orig, "vs_guided": e_guided,
                        "T_vs_original": np.where(ok_orig, np.abs(Z_T - originals.T), np.nan),
                        "T_vs_guided": np.where(ok_g, np.abs(Z_T - guided.T), np.nan)}
        cost_ratio = guided.cost[ok_g & ok_orig] / originals.cost[ok_g & ok_orig]
        # Is the prediction itself physically feasible? (independent re-check, when the problem has one)
        feas = validate_predictions(bundle, problem, tau, Z_X, Z_T, cfg.problem)
        feasibility[name] = {"pass_fraction": feas["pass_fraction"], "failed_checks": feas["failed_checks"],
                             "levels": feas.get("levels", {})}
        for ref, e in (("original", e_orig), ("guided", e_guided)):
            s = summarize_errors(e[np.isfinite(e)], ev.thresholds)
            eT = errors[name][f"T_vs_{ref}"]
            rows.append({"model": name, "iteration": k, "vs": ref, **s, "T_mean_abs": float(np.nanmean(eT)),
                         "prediction_feasible": feas["pass_fraction"],
                         "prediction_dynamic": feas.get("levels", {}).get("dynamic")})
        rows[-1]["guided_cost_over_optimal_median"] = float(np.median(cost_ratio)) if cost_ratio.size else float("nan")
        rows[-1]["guided_failed"] = int((~ok_g).sum())
    baselines = _baseline_rows(ctx, tau, originals, ok_orig, ch, rows, errors, feasibility)
    comparisons = []
    last = models[len(iterations) - 1][0]
    for other in [m[0] for m in models if m[0] != last] + baselines:
        for ref in ("vs_original", "vs_guided"):
            a, b = errors[last][ref], errors[other][ref]
            both = np.isfinite(a) & np.isfinite(b)
            if not both.any():  # baselines have no guided solves
                continue
            for stat in ("mean", "median"):
                ci = paired_bootstrap_ci(a[both], b[both], statistic=stat, n_boot=ev.n_boot, seed=ev.seed)
                comparisons.append({"a": last, "b": other, "errors": ref, "statistic": stat,
                                    **{k: float(v) for k, v in ci.items()}, "n": int(both.sum())})
    result = {"run_dir": str(rd.root), "problem": problem.name, "method": method.name, "split": split,
              "seed": int(seed), "central_fraction": ev.central_fraction, "n_test": int(ev.n_tasks),
              "error_channels": bundle.error_channel_names(problem), "error_unit": bundle.metric.unit,
              "rho": cfg.gtl.rho, "original_failed": int((~ok_orig).sum()), "rows": rows,
              "comparisons": comparisons, "prediction_feasibility": feasibility,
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

    ctx = open_run(run_dir, show_progress=False)
    rd, problem, bundle = ctx.rd, ctx.problem, ctx.bundle
    errors_path, results_path = rd.evaluation_file("errors"), rd.evaluation_file("results")
    if not errors_path.exists() or not results_path.exists():
        raise FileNotFoundError(f"{errors_path}: run `gtl evaluate --run-dir {run_dir}` first")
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
                channel_name=problem.state_names[ch], title=f"{problem.name}: {Path(run_dir).name}")


def format_evaluation(result: dict) -> str:
    thr = [k for k in result["rows"][0] if k.startswith("frac_above_")]
    cols = ["model", "vs", "n", "mean", "median", "mode", "p95", *thr, "T_mean_abs", "prediction_dynamic",
            "prediction_feasible"]
    lines = [f"problem {result['problem']}, {result['n_test']} {result.get('split', 'test')} tasks, norm-inf error on "
             f"{', '.join(result['error_channels'])} [{result.get('error_unit', '')}], rho = {result['rho']}", format_table(result["rows"], cols), "",
             "paired bootstrap (a - b, 95% CI):"]
    for c in result["comparisons"]:
        lines.append(f"  {c['statistic']:>6} {c['errors']:<12} {c['a']} - {c['b']}: {c['diff']:+.4g} "
                     f"[{c['low']:+.4g}, {c['high']:+.4g}] (n={c['n']})")
    return "\n".join(lines)
