"""Full GTL: ADMM on the consensus "optimal trajectories that the network reproduces exactly".

A fixed task set (iteration 0's tasks) is solved at every iteration. In scaled form, with Y the
solutions, Z = W(tau) the network's predictions and Lambda the multipliers (per task, in the guided
penalty's units: Lambda = (Lambda_X, gamma Lambda_T)), as the paper states it:

    iteration 0:  Y^0 = original optima, W^0 fitted on Y^0 (Regression), Lambda^0 = 0
    iteration k:  Y^k = argmin J/J0 + rho/2 D((X, gamma T) - Z^{k-1} + Lambda^{k-1})   (the guided solves)
                  W^k fitted on Y^k + Lambda^{k-1}, Z^k = W^k(tau)                     (the trainer)
                  Lambda^k = Lambda^{k-1} + alpha ((X^k, gamma T^k) - Z^k)             (published with Z^k)

so iteration 1 is a guided solve towards Z^0 without multipliers (Lambda^0 = 0; the first update
is after iteration 1). alpha is in (0, 1] (gtl_pipeline.config.GTLConfig refuses more).

Iteration k's shards store the multipliers its solves used (lam_X, lam_T = Lambda^{k-1}), so the
trainer's fit targets X + Lambda_X come from the shards alone. Every solve but the last iteration's
keeps its primal-dual iterate beside its shard, and the next iteration's solve of the same task
starts from it (`gtl.warm_start_from_iterates`; start='warm_iterate'), not from Z. A task whose solve
failed keeps its multipliers.

Residuals (method summary of every iteration, over the tasks whose solve succeeded, on the error
channels of the bundle, in the metric's unit):
  primal_residual_mean     mean_i ||X^k_i - Z^k_i||_inf
  primal_residual_sq_mean  mean_i ||X^k_i - Z^k_i||_inf^2          (the paper's stopping quantity)
  dual_residual_mean       rho * mean_i ||Z^k_i - Z^{k-1}_i||_inf   (every task; k >= 1, None at k = 0)
  multiplier_change_mean   mean_i ||Lambda^k_i - Lambda^{k-1}_i||_inf (0 at k = 0: Lambda^0 = 0)

Stopping (after iteration k >= 1; `stop_rule` in the summary names the rule that fired): the
multiplier change at most `gtl.admm_tol`; or the paper's rule, primal_residual_sq_mean no longer
decreasing (>= that of iteration k-1); or `gtl.max_iterations`. Held-out evaluation solves the guided
problem with Lambda = 0.

Model selection. W^k is fitted by `orchestrator.train.train_stage` with the config's training
section: by default a `training.val_fraction` hold-out of the fixed task set selects the model, and
those held-out tasks' Z is a generalisation prediction whose error accumulates in their
multipliers. `GTL.validation_set` gives the original optima of the separate validation tasks
(`evaluation.validation_seed`, the ones `gtl evaluate --split validation` solves); passing them as
`train(..., validation=...)` fits every task of the fixed set and selects on them (iteration.py
passes it to train_stage).
"""
from __future__ import annotations

import numpy as np

from gtl_pipeline.checks import check
from orchestrator.sampling import sample_tasks
from orchestrator.tasks import TaskSet

from .base import Method


def multiplier_update(lam_X, lam_T, X, T, Z_X, Z_T, alpha: float, gamma: float, ok):
    """Lambda + alpha ((X, gamma T) - Z), where the solve succeeded (`ok`); unchanged elsewhere."""
    okX = np.asarray(ok, bool)[:, None, None]
    new_X = np.where(okX, lam_X + alpha * (X - Z_X), lam_X)
    new_T = np.where(ok, lam_T + alpha * gamma * (T - Z_T), lam_T)
    return new_X, new_T


def _norm_inf(A: np.ndarray, ch) -> np.ndarray:
    """Per task, the max over samples and the channels `ch` of |A| ([n, L_T, p] -> [n])."""
    return np.abs(A)[:, :, ch].max(axis=(1, 2))


def _mean(values: np.ndarray, ok: np.ndarray) -> float:
    return float(np.mean(values[ok])) if ok.any() else float("nan")


class GTL(Method):
    name = "gtl"

    def check_config(self) -> None:
        check(self.gtl.alpha > 0, "gtl.alpha", f"full GTL needs alpha > 0 (alpha = 0 is GTL-0), got {self.gtl.alpha!r}")
        check(self.gtl.rho > 0, "gtl.rho", "full GTL needs rho > 0")

    def validation_set(self, ctx) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(tau, X, T) of the original optima of the validation tasks (`evaluation.validation_seed`,
        `evaluation.n_tasks`, `evaluation.central_fraction`), solved once into the evaluation folder
        `validation_originals` that `gtl evaluate --split validation` uses too (idempotent): the
        separate set full GTL's model selection should use (`train(..., validation=...)`)."""
        from orchestrator.evaluation import solve_set
        from orchestrator.sampling import VALIDATION_ITERATION, central
        from orchestrator.train import fit_targets

        ev = ctx.cfg.evaluation
        space = central(ctx.problem.task_space, ev.central_fraction)
        tasks = TaskSet(*sample_tasks(space, ev.n_tasks, ev.validation_seed, VALIDATION_ITERATION))
        originals = solve_set(ctx, "validation_originals", tasks, VALIDATION_ITERATION)
        tau, X, T, _ = fit_targets([originals])
        return tau, X, T

    # ------------------------------------------------------------------ plan
    def _fixed(self, ctx) -> TaskSet:
        return self.fresh_tasks(ctx, 0)

    def guided(self, k: int) -> bool:
        return k > 0

    def tasks(self, ctx, k: int) -> TaskSet:
        base = self._fixed(ctx)
        keep = self.gtl.warm_start_from_iterates and k + 1 < self.gtl.max_iterations
        if k == 0:
            return TaskSet(base.task_ids, base.tau, keep_iterates=keep)
        state = self._state(ctx, k - 1)
        warm = self._iterates(ctx, k - 1, base.task_ids) if self.gtl.warm_start_from_iterates else None
        return TaskSet(base.task_ids, base.tau, state["lam_X"], state["lam_T"], warm=warm, keep_iterates=keep)

    @staticmethod
    def _iterates(ctx, k: int, task_ids) -> dict | None:
        """Iteration k's stored iterates in the order of `task_ids` (NaN rows where none), or None."""
        from storage.iterates import iterate_path, read_iterates

        found = [it for it in (read_iterates(iterate_path(p)) for p in ctx.rd.shards_of(k, "trajectories").recorded())
                 if it is not None]
        if not found:
            return None
        sizes = {(it["w"].shape[1], it["lam_g"].shape[1]) for it in found}
        if len(sizes) != 1:
            return None
        (n_w, n_g), = sizes
        where = {int(t): (j, r) for j, it in enumerate(found) for r, t in enumerate(it["task_id"])}
        out = {"warm_w": np.full((len(task_ids), n_w), np.nan), "warm_lam_g": np.full((len(task_ids), n_g), np.nan),
               "warm_lam_x": np.full((len(task_ids), n_w), np.nan)}
        for i, t in enumerate(task_ids):
            if int(t) in where:
                j, r = where[int(t)]
                for key, name in (("warm_w", "w"), ("warm_lam_g", "lam_g"), ("warm_lam_x", "lam_x")):
                    out[key][i] = found[j][name][r]
        return out

    def training_iterations(self, k: int) -> list[int]:
        return [k]

    def init_from(self, k: int) -> int | None:
        return k - 1 if k > 0 and self.gtl.warm_start_network else None

    def label(self, k: int) -> str:
        return "regression" if k == 0 else f"gtl_iter{k}"

    # ------------------------------------------------------------ multipliers
    def _solutions(self, ctx, k: int):
        """Iteration k's verified solutions in the fixed task set's order, and that task set."""
        base = self._fixed(ctx)
        batch = ctx.rd.shards_of(k, "trajectories").read_trajectories()
        batch = batch.select(np.argsort(batch.task_id))
        if not np.array_equal(batch.task_id, np.sort(base.task_ids)):
            raise RuntimeError(f"iteration {k}: its solutions are not the fixed task set of full GTL")
        return batch.select(np.searchsorted(batch.task_id, base.task_ids)), base  # back to the task set's order

    @staticmethod
    def _predict(ctx, k: int, tau: np.ndarray):
        from gtl_pipeline.training import load_checkpoint

        return load_checkpoint(ctx.rd.checkpoint(k))[0].predict(tau)

    def _state(self, ctx, k: int) -> dict:
        """Lambda^k and the residuals of iteration k (from its verified shards, W^k and W^{k-1}), cached."""
        key = ("gtl_state", k)
        if key in ctx.cache:
            return ctx.cache[key]
        batch, base = self._solutions(ctx, k)
        Z_X, Z_T = self._predict(ctx, k, base.tau)
        n, L, p = len(base), ctx.problem.L_T, ctx.problem.p
        lam_X = batch.lam_X if batch.lam_X is not None else np.zeros((n, L, p))
        lam_T = batch.lam_T if batch.lam_T is not None else np.zeros(n)
        ok = batch.converged
        if k == 0:  # the paper: Lambda^0 = 0 (the first update follows iteration 1's solves)
            new_X, new_T = np.zeros((n, L, p)), np.zeros(n)
        else:
            new_X, new_T = multiplier_update(lam_X, lam_T, np.nan_to_num(batch.X), np.nan_to_num(batch.T), Z_X, Z_T,
                                             self.gtl.alpha, self.gtl.gamma, ok)
        ch = ctx.bundle.error_indices(ctx.problem)
        residual = _norm_inf(np.nan_to_num(batch.X) - Z_X, ch)
        dual = None
        if k > 0:  # rho ||Z^k - Z^{k-1}||: how far the consensus variable moved
            Z_prev, _ = self._predict(ctx, k - 1, base.tau)
            dual = float(self.gtl.rho * np.mean(_norm_inf(Z_X - Z_prev, ch)))
        state = {"lam_X": new_X, "lam_T": new_T,
                 "multiplier_change_mean": _mean(_norm_inf(new_X - lam_X, ch), ok),
                 "primal_residual_mean": _mean(residual, ok),
                 "primal_residual_sq_mean": _mean(residual**2, ok),
                 "dual_residual_mean": dual}
        ctx.cache[key] = state
        return state

    def summary(self, ctx, k: int) -> dict:
        s = self._state(ctx, k)
        return {key: s[key] for key in ("multiplier_change_mean", "primal_residual_mean", "primal_residual_sq_mean",
                                        "dual_residual_mean")} | {"stop_rule": self.stop_rule(ctx, k)}

    def stop_rule(self, ctx, k: int) -> str | None:
        """Which rule ends the run after iteration k (None: go on)."""
        if k == 0:
            return "max_iterations" if k + 1 >= self.gtl.max_iterations else None
        now, before = self._state(ctx, k), self._state(ctx, k - 1)
        if now["multiplier_change_mean"] <= self.gtl.admm_tol:
            return "multiplier_change_below_admm_tol"
        if not now["primal_residual_sq_mean"] < before["primal_residual_sq_mean"]:
            return "primal_residual_sq_not_decreasing"  # the paper's rule (NaN, no successful solve, stops too)
        if k + 1 >= self.gtl.max_iterations:
            return "max_iterations"
        return None

    def should_stop(self, ctx, k: int) -> bool:
        if k + 1 >= self.gtl.max_iterations:  # no state needed to know that
            return True
        return self.stop_rule(ctx, k) is not None
