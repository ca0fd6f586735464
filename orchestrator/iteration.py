"""One GTL-0 iteration of a run directory: plan -> solve -> train -> publish targets.

Iteration 0 is plain Regression: sample N tasks, solve the original problems, train W^0.
Iteration k >= 1 solves the guided problems of the tasks that iteration k-1 published (fresh tasks,
Z = W^{k-1}(tau), warm-started from Z), then retrains from W^{k-1}. Every stage is resumable: a
finished shard is not recomputed, a finished checkpoint is not retrained.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from gtl_pipeline.config import RunConfig, config_to_yaml, load_config, parse_config
from orchestrator.dispatch import ShardJob, dispatch_shards
from orchestrator.executors import make_executor
from orchestrator.sampling import sample_tasks, shard_slices
from storage import RunDir, TaskBatch, TrajectoryBatch, read_shard_info, read_trajectory_shard, write_task_shard
from storage.atomic import atomic_write_bytes
from workers.solve_shard import shard_meta


def open_run(run_dir: str | os.PathLike, config_path: str | os.PathLike | None = None) -> tuple[RunDir, RunConfig]:
    """Create a run from a config, or resume one. A resumed run keeps its own config snapshot;
    passing a different config for an existing run is an error (the run's meaning would change)."""
    rd = RunDir(run_dir)
    if rd.exists():
        cfg = parse_config(rd.config(), str(rd.root / "config.yaml"))
        if config_path is not None:
            given = load_config(config_path)
            rd.create(given.raw, config_to_yaml(given))  # raises RunDirError naming the differing keys
        return rd, cfg
    cfg = load_config(config_path)
    rd.create(cfg.raw, config_to_yaml(cfg))
    return rd, cfg


def _executor_factory(cfg: RunConfig):
    return lambda: make_executor(cfg.execution.executor, cfg.execution.n_workers)


def write_tasks(rd: RunDir, cfg: RunConfig, problem, folder: Path, iteration: int, task_ids, tau,
                Z_X=None, Z_T=None, rho: float = 0.0, record_iteration: int | None = None) -> list[Path]:
    """Split tasks into task shards under `folder` (skipping shards already written identically).

    `record_iteration` is the manifest's iteration of the folder: targets for iteration k+1 live in
    (and are recorded under) iteration k, the iteration that published them."""
    rec = iteration if record_iteration is None else record_iteration
    meta = shard_meta(problem, iteration, rho=rho, gamma=cfg.gtl.gamma)
    paths = []
    for i, sl in enumerate(shard_slices(len(task_ids), cfg.gtl.shard_size)):
        path = folder / f"{RunDir.shard_name(i)}.parquet"
        kind = "targets" if Z_X is not None else "tasks"
        batch = TaskBatch(task_id=task_ids[sl], iteration=iteration, tau=tau[sl],
                          Z_X=None if Z_X is None else Z_X[sl], Z_T=None if Z_T is None else Z_T[sl])
        if not rd.shard_is_complete(rec, kind, path):
            rd.prepare_shard(rec, kind, path)
            write_task_shard(path, meta, batch)
            rd.record_shard(rec, kind, path, len(batch))
        paths.append(path)
    return paths


def task_shards_for(rd: RunDir, cfg: RunConfig, problem, k: int) -> list[Path]:
    if k == 0:
        ids, tau = sample_tasks(problem.task_space, cfg.gtl.n_tasks, cfg.gtl.seed, 0)
        return write_tasks(rd, cfg, problem, rd.tasks_dir(0), 0, ids, tau)
    if not sorted(rd.targets_dir(k - 1).glob("shard_*.parquet")):
        publish_targets(rd, cfg, problem, k - 1)
    return sorted(rd.targets_dir(k - 1).glob("shard_*.parquet"))


def solve_stage(rd: RunDir, cfg: RunConfig, problem, k: int, task_shards: list[Path], show_progress=True,
                out_dir: Path | None = None, desc: str | None = None) -> list[dict]:
    """Solve task shards into out_dir (default: iteration k's trajectories), skipping finished shards."""
    out_dir = Path(out_dir) if out_dir is not None else rd.trajectories_dir(k)
    out_dir.mkdir(parents=True, exist_ok=True)
    jobs = []
    for i, ts in enumerate(task_shards):
        out = out_dir / f"{RunDir.shard_name(i)}.parquet"
        if rd.shard_is_complete(k, "trajectories", out):
            continue
        rd.prepare_shard(k, "trajectories", out)
        rd.prepare_shard(k, "mcap", out.with_suffix(".mcap"))
        jobs.append(ShardJob(i, str(ts), str(out), read_shard_info(ts)["rows"]))  # footer only: no Z tensors read
    return dispatch_shards(_executor_factory(cfg), jobs, cfg.problem, rd, k,
                           warm_from_targets=cfg.gtl.warm_start_from_targets, show_progress=show_progress,
                           desc=desc or f"iter {k} solve")


def load_trajectories(rd: RunDir, k: int, folder: Path | None = None) -> TrajectoryBatch:
    folder = Path(folder) if folder is not None else rd.trajectories_dir(k)
    shards = sorted(folder.glob("shard_*.parquet"))
    if not shards:
        raise FileNotFoundError(f"{folder}: no trajectory shards")
    return TrajectoryBatch.concat([read_trajectory_shard(s)[1] for s in shards])


def set_torch_threads(cfg: RunConfig) -> None:
    import torch

    # The solvers are idle while training: let torch use every core (TrainConfig.num_threads may override).
    torch.set_num_threads(os.cpu_count() or 1)


def training_targets(batches: list[TrajectoryBatch]) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(tau, X + Lambda_X, T + Lambda_T) of the successful solves of several batches, and the failure count."""
    tau, X, T, n_failed = [], [], [], 0
    for data in batches:
        ok = data.outcome != "failed"
        n_failed += int((~ok).sum())
        lam_X = data.lam_X[ok] if data.lam_X is not None else 0.0  # full GTL: fit the shifted solutions
        lam_T = data.lam_T[ok] if data.lam_T is not None else 0.0
        tau.append(data.tau[ok])
        X.append(data.X[ok] + lam_X)
        T.append(data.T[ok] + lam_T)
    return np.concatenate(tau), np.concatenate(X), np.concatenate(T), n_failed


def train_stage(rd: RunDir, cfg: RunConfig, problem, k: int, show_progress=True) -> dict:
    """Fit W^k on the successful solves of the last `gtl.train_window` iterations, warm-started from W^{k-1}."""
    from gtl_pipeline.training import load_checkpoint, save_checkpoint, train

    set_torch_threads(cfg)
    first = 0 if cfg.gtl.train_window == 0 else max(0, k - cfg.gtl.train_window + 1)
    tau, X, T, n_failed = training_targets([load_trajectories(rd, j) for j in range(first, k + 1)])
    if len(tau) < 2:
        raise RuntimeError(f"iteration {k}: only {len(tau)} successful solves; nothing to train on")
    init_state = None
    if k > 0 and cfg.gtl.warm_start_network:
        prev, _ = load_checkpoint(rd.checkpoint_path(k - 1))
        init_state = prev.state_dict()
    bar = None
    if show_progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.training.epochs, desc=f"iter {k} train", unit="epoch", dynamic_ncols=True)

    def progress(info: dict):
        if bar is not None:
            bar.update(1)
            bar.set_postfix({key: f"{v:.3g}" for key, v in info.items() if key.endswith("loss")})

    result = train(tau, X, T, cfg.training, cfg.network, init_state=init_state, progress=progress)
    if bar is not None:
        bar.close()
    summary = {"iteration": k, "n_train": result.n_train, "n_val": result.n_val, "best_epoch": result.best_epoch,
               "best_val_loss": float(result.best_val_loss), "wall_time_s": float(result.wall_time_s),
               "n_failed_excluded": n_failed, "warm_start": init_state is not None,
               "trained_on_iterations": list(range(first, k + 1))}
    save_checkpoint(rd.checkpoint_path(k), result.net,
                    {"problem": problem.name, "state_names": problem.state_names,
                     "param_names": problem.task_space.names, "iteration": k, "training": summary})
    atomic_write_bytes(rd.training_path(k), json.dumps({**summary, "history": result.history}, indent=1).encode())
    return summary


def publish_targets(rd: RunDir, cfg: RunConfig, problem, k: int) -> list[Path]:
    """Sample the fresh tasks of iteration k+1 and publish Z = W^k(tau) for them."""
    from gtl_pipeline.training import load_checkpoint

    net, _ = load_checkpoint(rd.checkpoint_path(k))
    ids, tau = sample_tasks(problem.task_space, cfg.gtl.n_tasks, cfg.gtl.seed, k + 1)
    Z_X, Z_T = net.predict(tau)
    return write_tasks(rd, cfg, problem, rd.targets_dir(k), k + 1, ids, tau, Z_X=Z_X, Z_T=Z_T, rho=cfg.gtl.rho,
                       record_iteration=k)


def guidance_stats(batch: TrajectoryBatch, cost_scale: float, rho: float) -> dict:
    """rho * D / (J / J0): how hard the guidance pulls against optimality (median over solved tasks)."""
    ok = (batch.outcome != "failed") & np.isfinite(batch.guide_distance)
    if not ok.any() or rho == 0:
        return {}
    ratio = rho * batch.guide_distance[ok] / (batch.cost[ok] / cost_scale)
    return {"rho": rho, "median_rho_D_over_J": float(np.median(ratio)), "p90_rho_D_over_J": float(np.percentile(ratio, 90)),
            "median_D": float(np.median(batch.guide_distance[ok]))}


def run_iteration(run_dir: str | os.PathLike, config_path=None, show_progress: bool = True) -> dict:
    """Run the next iteration of the run (creating the run first if needed). Returns a summary."""
    rd, cfg = open_run(run_dir, config_path)
    problem = cfg.make_problem()
    k = rd.next_iteration()
    t0 = time.perf_counter()
    rd.set_iteration_state(k, "solving")
    shards = task_shards_for(rd, cfg, problem, k)
    reports = solve_stage(rd, cfg, problem, k, shards, show_progress)
    t_solve = time.perf_counter() - t0
    data = load_trajectories(rd, k)
    vals, cnt = np.unique(data.outcome, return_counts=True)
    counts = {str(v): int(c) for v, c in zip(vals, cnt)}
    guide = guidance_stats(data, problem.cost_scale, cfg.gtl.rho if k > 0 else 0.0)
    starts = {str(v): int(c) for v, c in zip(*np.unique(data.start, return_counts=True))}
    rd.set_iteration_state(k, "training", counts=counts, starts=starts, guidance=guide, solve_wall_s=t_solve)
    train_summary = train_stage(rd, cfg, problem, k, show_progress)
    t_train = time.perf_counter() - t0 - t_solve
    publish_targets(rd, cfg, problem, k)
    total = time.perf_counter() - t0
    rd.set_iteration_state(k, "done", train=train_summary, train_wall_s=t_train, wall_s=total)
    return {"iteration": k, "method": "regression" if k == 0 else "gtl0", "counts": counts, "starts": starts,
            "guidance": guide, "train": train_summary, "solve_wall_s": t_solve, "train_wall_s": t_train,
            "wall_s": total, "run_dir": str(rd.root), "new_shards": len(reports)}


def run(run_dir, config_path=None, iterations: int = 1, show_progress: bool = True) -> list[dict]:
    return [run_iteration(run_dir, config_path if i == 0 else None, show_progress) for i in range(iterations)]
