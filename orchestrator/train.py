"""The training stage: fit W^k on verified solutions, save its checkpoint, record it.

`fit_network` is the one "fit on these optima, save a checkpoint" of the orchestrator: the stage's
W^k, the evaluation's equal-data control and the benchmarks' retrainings all go through it, with
the problem's norm (metric channels for model selection, channel weights for the loss).
"""
from __future__ import annotations

import json
import os
import sys
import time
import numpy as np

from orchestrator.errors import NotEnoughSolvesError
from orchestrator.solve import load_trajectories
from storage import TrajectoryBatch
from storage.atomic import atomic_write_bytes


def set_torch_threads() -> None:
    """The solvers are idle while training: let torch use every core."""
    import torch

    torch.set_num_threads(os.cpu_count() or 1)


def fit_targets(batches: list[TrajectoryBatch], gamma: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(tau, X + Lambda_X, T + Lambda_T) of the successful solves of several batches, and the failure count.

    The stored lam_T is in the guided penalty's units (gamma Lambda_T, see problems/solver.py), hence /gamma."""
    tau, X, T, n_failed = [], [], [], 0
    for data in batches:
        ok = data.converged
        n_failed += int((~ok).sum())
        lam_X = data.lam_X[ok] if data.lam_X is not None else 0.0  # full GTL: fit the shifted solutions
        lam_T = data.lam_T[ok] / gamma if data.lam_T is not None else 0.0
        tau.append(data.tau[ok])
        X.append(data.X[ok] + lam_X)
        T.append(data.T[ok] + lam_T)
    return np.concatenate(tau), np.concatenate(X), np.concatenate(T), n_failed


def training_norm(run) -> dict:
    """What train() needs of the problem: the metric's channels (model selection) and the channel
    weights of the guided penalty D (the loss: one norm for the fit and ADMM's penalty)."""
    return {"error_channels": run.bundle.error_indices(run.problem), "channel_weights": run.problem.channel_weights()}


def fit_network(run, tau, X, T, path: str | os.PathLike, meta=None, training=None,
                init_state=None, validation=None, progress=None, threads: int | None = None):
    """Train on (tau, X, T) with the run's network and training sections (or `training`), save the
    checkpoint at `path` with the problem's names and task ranges plus `meta` (a dict, or a function
    of train()'s result giving one); returns train()'s result. `threads`: torch threads (default:
    every core, the solvers being idle)."""
    from gtl_pipeline.training import save_checkpoint, train

    if threads is None:
        set_torch_threads()
    else:
        import torch

        torch.set_num_threads(threads)
    pb = run.problem
    result = train(tau, X, T, training or run.cfg.training, run.cfg.network, init_state=init_state,
                   progress=progress, validation=validation, **training_norm(run))
    save_checkpoint(path, result.net, {"problem": pb.name, "state_names": pb.state_names,
                                       "param_names": pb.task_space.names,
                                       # the task ranges trained on: `gtl predict` refuses tasks outside them
                                       "param_low": [float(v) for v in pb.task_space.low],
                                       "param_high": [float(v) for v in pb.task_space.high],
                                       **((meta(result) if callable(meta) else meta) or {})})
    return result


def _progress(run, k: int):
    """tqdm on a terminal, a plain line every few seconds in a cluster log; (callback, close)."""
    bar, plain = None, {"last": time.perf_counter()}
    shown = ("train_loss", "val_loss", "val_metric_median")
    if run.show_progress and sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=None, desc=f"iter {k} train", unit="step", dynamic_ncols=True)

    def progress(info: dict):
        if bar is not None:
            bar.total = info["steps_total"]
            bar.update(info["step"] - bar.n)
            bar.set_postfix({key: f"{info[key]:.3g}" for key in shown if info.get(key) is not None})
        elif run.show_progress and (time.perf_counter() - plain["last"] >= 5.0 or info["step"] == info["steps_total"]):
            plain["last"] = time.perf_counter()
            vals = ", ".join(f"{key} {info[key]:.3g}" for key in shown if info.get(key) is not None)
            print(f"iter {k} train: step {info['step']}/{info['steps_total']} ({vals})", file=sys.stderr, flush=True)

    return progress, (bar.close if bar is not None else (lambda: None))


def train_stage(run, k: int, iterations: list[int], init_from: int | None = None, validation=None) -> dict:
    """Fit W^k on the successful solves of `iterations`, starting from W^{init_from} (or from scratch);
    `validation` (tau, X, T): the set that selects the model (None: a hold-out of the training data)."""
    from gtl_pipeline.training import load_checkpoint

    tau, X, T, n_failed = fit_targets([load_trajectories(run, j) for j in iterations], run.cfg.gtl.gamma)
    if len(tau) < 2:
        raise NotEnoughSolvesError(f"iteration {k}: only {len(tau)} successful solves (of {len(tau) + n_failed}) in "
                                   f"iterations {list(iterations)}; nothing to train on (check the problem options)")
    init_state = None
    if init_from is not None:
        init_state = load_checkpoint(run.rd.checkpoint(init_from))[0].state_dict()

    def summary_of(result) -> dict:
        return {"iteration": k, "n_train": result.n_train, "n_val": result.n_val, "best_epoch": result.best_epoch,
                "best_step": result.best_step, "steps_run": result.steps_run, "selected_by": result.selected_by,
                "best_val_metric": result.best_val_metric, "best_train_metric": result.best_train_metric,
                "train_samples_per_s": float(result.train_samples_per_s),
                "best_val_loss": float(result.best_val_loss), "wall_time_s": float(result.wall_time_s),
                "n_failed_excluded": n_failed, "warm_start": init_state is not None,
                "trained_on_iterations": list(iterations)}

    path = run.rd.checkpoint_path(k)
    run.rd.prepare_shard(k, "checkpoint", path)
    progress, close = _progress(run, k)
    result = fit_network(run, tau, X, T, path, lambda r: {"iteration": k, "training": summary_of(r)},
                         init_state=init_state, validation=validation, progress=progress)
    close()
    summary = summary_of(result)
    run.rd.record_shard(k, "checkpoint", path, len(tau))
    atomic_write_bytes(run.rd.training_path(k), json.dumps({**summary, "history": result.history}, indent=1).encode())
    return summary
