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

import json
from pathlib import Path

import numpy as np

from gtl_pipeline.metrics import format_table, norm_inf_error, paired_bootstrap_ci, summarize_errors
from orchestrator.iteration import (load_trajectories, open_run, sample_tasks, set_torch_threads, solve_stage,
                                    training_targets, write_tasks)
from orchestrator.sampling import EVALUATION_ITERATION
from storage import RunDir
from storage.atomic import atomic_write_bytes, sha256_file

EV = EVALUATION_ITERATION


def _solved(rd, cfg, problem, name, ids, tau, Z_X=None, Z_T=None, rho=0.0, show_progress=True):
    """Task shards + solutions under evaluation/<name>/ (idempotent)."""
    base = rd.evaluation_dir() / name
    shards = write_tasks(rd, cfg, problem, base / "tasks", EV, ids, tau, Z_X=Z_X, Z_T=Z_T, rho=rho)
    solve_stage(rd, cfg, problem, EV, shards, show_progress, out_dir=base / "trajectories", desc=f"eval {name}")
    batch = load_trajectories(rd, EV, base / "trajectories")
    order = np.argsort(batch.task_id)
    return batch.select(order)


def _control_model(rd, cfg, problem, k_max: int, show_progress=True):
    """Regression on original optima of the (k_max+1) * N tasks that GTL-0 saw up to iteration k_max."""
    from gtl_pipeline.training import save_checkpoint, train

    path = rd.evaluation_dir() / f"control_regression_upto_{k_max:03d}.pt"
    parts = [load_trajectories(rd, 0)]
    for k in range(1, k_max + 1):
        ids, tau = sample_tasks(problem.task_space, cfg.gtl.n_tasks, cfg.gtl.seed, k)
        parts.append(_solved(rd, cfg, problem, f"control_originals_iter_{k:03d}", ids, tau, show_progress=show_progress))
    n_seen = sum(len(p) for p in parts)  # tasks seen, as GTL-0 counts them (failed solves included)
    if path.exists():
        return path, n_seen
    tau, X, T, _ = training_targets(parts)
    set_torch_threads(cfg)
    res = train(tau, X, T, cfg.training, cfg.network)
    save_checkpoint(path, res.net, {"problem": problem.name, "control_upto": k_max, "n_tasks": n_seen,
                                    "param_names": problem.task_space.names, "state_names": problem.state_names})
    return path, n_seen


def evaluate_run(run_dir, control: bool = True, show_progress: bool = True) -> dict:
    from gtl_pipeline.training import load_checkpoint

    rd, cfg = open_run(run_dir)
    problem = cfg.make_problem()
    ev = cfg.evaluation
    iterations = rd.completed_iterations()
    if not iterations:
        raise RuntimeError(f"{rd.root}: no completed iteration to evaluate")
    ids, tau = sample_tasks(problem.task_space, ev.n_tasks, ev.seed, EV)
    originals = _solved(rd, cfg, problem, "originals", ids, tau, show_progress=show_progress)
    models = [(("regression" if k == 0 else f"gtl0_iter{k}"), rd.checkpoint_path(k), k) for k in iterations]
    if control and iterations[-1] > 0:
        path, n_seen = _control_model(rd, cfg, problem, iterations[-1], show_progress)
        models.append((f"regression_control_{n_seen}tasks", path, None))
    ch = problem.error_channels
    ok_orig = originals.outcome != "failed"
    from gtl_pipeline.validation import validate_batch

    rows, errors, feasibility = [], {}, {}
    for name, path, k in models:
        Z_X, Z_T = load_checkpoint(path)[0].predict(tau)
        # The folder is keyed by the checkpoint's checksum: a retrained network gets fresh guided
        # solves instead of silently reusing those of its predecessor.
        key = sha256_file(path)[:10]
        guided = _solved(rd, cfg, problem, f"guided_{name}_{key}", ids, tau, Z_X=Z_X, Z_T=Z_T, rho=cfg.gtl.rho,
                         show_progress=show_progress)
        ok_g = guided.outcome != "failed"
        e_orig = np.where(ok_orig, norm_inf_error(Z_X, originals.X, ch), np.nan)
        e_guided = np.where(ok_g, norm_inf_error(Z_X, guided.X, ch), np.nan)
        errors[name] = {"vs_original": e_orig, "vs_guided": e_guided}
        cost_ratio = guided.cost[ok_g & ok_orig] / originals.cost[ok_g & ok_orig]
        # Is the prediction itself physically feasible? (independent re-check: Pinocchio / numpy)
        feas = validate_batch(problem.name, problem.task_space.names, tau, Z_X, Z_T, problem_config=cfg.problem)
        feasibility[name] = {"pass_fraction": feas["pass_fraction"], "failed_checks": feas["failed_checks"]}
        for ref, e in (("original", e_orig), ("guided", e_guided)):
            s = summarize_errors(e[np.isfinite(e)], ev.thresholds)
            rows.append({"model": name, "iteration": k, "vs": ref, **s, "prediction_feasible": feas["pass_fraction"]})
        rows[-1]["guided_cost_over_optimal_median"] = float(np.median(cost_ratio)) if cost_ratio.size else float("nan")
        rows[-1]["guided_failed"] = int((~ok_g).sum())
    comparisons = []
    last = models[len(iterations) - 1][0]
    for other in [m[0] for m in models if m[0] != last]:
        for ref in ("vs_original", "vs_guided"):
            a, b = errors[last][ref], errors[other][ref]
            both = np.isfinite(a) & np.isfinite(b)
            for stat in ("mean", "median"):
                ci = paired_bootstrap_ci(a[both], b[both], statistic=stat, n_boot=ev.n_boot, seed=ev.seed)
                comparisons.append({"a": last, "b": other, "errors": ref, "statistic": stat,
                                    **{k: float(v) for k, v in ci.items()}, "n": int(both.sum())})
    result = {"run_dir": str(rd.root), "problem": problem.name, "n_test": int(ev.n_tasks),
              "error_channels": [problem.state_names[i] for i in ch], "rho": cfg.gtl.rho,
              "original_failed": int((~ok_orig).sum()), "rows": rows, "comparisons": comparisons,
              "prediction_feasibility": feasibility}
    out = rd.evaluation_dir() / "results.json"
    atomic_write_bytes(out, json.dumps(result, indent=1, default=float).encode())
    np.savez(rd.evaluation_dir() / "errors.npz",
             **{f"{m}__{r}": v for m, d in errors.items() for r, v in d.items()})
    return result


def format_evaluation(result: dict) -> str:
    thr = [k for k in result["rows"][0] if k.startswith("frac_above_")]
    cols = ["model", "vs", "n", "mean", "median", "mode", *thr, "prediction_feasible"]
    lines = [f"problem {result['problem']}, {result['n_test']} held-out tasks, norm-inf error on "
             f"{', '.join(result['error_channels'])}, rho = {result['rho']}", format_table(result["rows"], cols), "",
             "paired bootstrap (a - b, 95% CI):"]
    for c in result["comparisons"]:
        lines.append(f"  {c['statistic']:>6} {c['errors']:<12} {c['a']} - {c['b']}: {c['diff']:+.4g} "
                     f"[{c['low']:+.4g}, {c['high']:+.4g}] (n={c['n']})")
    return "\n".join(lines)
