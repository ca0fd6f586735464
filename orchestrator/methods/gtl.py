"""Full GTL: ADMM on the consensus "optimal trajectories that the network reproduces exactly".

A fixed task set (iteration 0's tasks) is solved at every iteration. In scaled form, with Y the
solutions, Z = W(tau) the network's predictions and Lambda the multipliers (per task, in the guided
penalty's units: Lambda = (Lambda_X, gamma Lambda_T)):

    iteration 0:  Y^0 = original optima, Lambda^{-1} = 0
    iteration k:  Y^k = argmin J/J0 + rho/2 D((X, gamma T) - Z^{k-1} + Lambda^{k-1})   (the guided solves)
                  W^k fitted on Y^k + Lambda^{k-1}, Z^k = W^k(tau)                     (the trainer)
                  Lambda^k = Lambda^{k-1} + alpha ((X^k, gamma T^k) - Z^k)             (published with Z^k)

Iteration k's shards store the multipliers its solves used (lam_X, lam_T = Lambda^{k-1}), so the
trainer's fit targets X + Lambda_X come from the shards alone. Every solve but the last iteration's
keeps its primal-dual iterate beside its shard, and the next iteration's solve of the same task
starts from it (`gtl.warm_start_from_iterates`; start='warm_iterate'), not from Z. A task whose solve failed keeps its
multipliers. The run stops when the mean multiplier change (norm-inf over the error channels) is at
most `gtl.admm_tol`, when the primal residual mean ||X^k - Z^k|| stops decreasing, or after
`gtl.max_iterations`. Held-out evaluation solves the guided problem with Lambda = 0.
"""
from __future__ import annotations

import numpy as np

from gtl_pipeline.checks import check
from orchestrator.sampling import sample_tasks
from orchestrator.stages import TaskSet

from .base import Method


def multiplier_update(lam_X, lam_T, X, T, Z_X, Z_T, alpha: float, gamma: float, ok):
    """Lambda + alpha ((X, gamma T) - Z), where the solve succeeded (`ok`); unchanged elsewhere."""
    okX = np.asarray(ok, bool)[:, None, None]
    new_X = np.where(okX, lam_X + alpha * (X - Z_X), lam_X)
    new_T = np.where(ok, lam_T + alpha * gamma * (T - Z_T), lam_T)
    return new_X, new_T


class GTL(Method):
    name = "gtl"

    def check_config(self) -> None:
        check(self.gtl.alpha > 0, "gtl.alpha", f"full GTL needs alpha > 0 (alpha = 0 is GTL-0), got {self.gtl.alpha!r}")
        check(self.gtl.rho > 0, "gtl.rho", "full GTL needs rho > 0")

    # ------------------------------------------------------------------ plan
    def _fixed(self, ctx) -> TaskSet:
        return TaskSet(*sample_tasks(ctx.problem.task_space, self.gtl.n_tasks, self.gtl.seed, 0))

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
    def _state(self, ctx, k: int) -> dict:
        """Lambda^k and the residuals of iteration k (from its verified shards and W^k), cached."""
        key = ("gtl_state", k)
        if key in ctx.cache:
            return ctx.cache[key]
        from gtl_pipeline.training import load_checkpoint

        base = self._fixed(ctx)
        batch = ctx.rd.shards_of(k, "trajectories").read_trajectories()
        order = np.argsort(batch.task_id)
        batch = batch.select(order)
        if not np.array_equal(batch.task_id, np.sort(base.task_ids)):
            raise RuntimeError(f"iteration {k}: its solutions are not the fixed task set of full GTL")
        idx = np.searchsorted(batch.task_id, base.task_ids)  # back to the task set's order
        batch = batch.select(idx)
        Z_X, Z_T = load_checkpoint(ctx.rd.checkpoint(k))[0].predict(base.tau)
        n, L, p = len(base), ctx.problem.L_T, ctx.problem.p
        lam_X = batch.lam_X if batch.lam_X is not None else np.zeros((n, L, p))
        lam_T = batch.lam_T if batch.lam_T is not None else np.zeros(n)
        ok = batch.outcome != "failed"
        new_X, new_T = multiplier_update(lam_X, lam_T, np.nan_to_num(batch.X), np.nan_to_num(batch.T), Z_X, Z_T,
                                         self.gtl.alpha, self.gtl.gamma, ok)
        ch = ctx.bundle.error_indices(ctx.problem)
        change = np.abs(new_X - lam_X)[:, :, ch].max(axis=(1, 2))
        residual = np.abs(batch.X - Z_X)[:, :, ch].max(axis=(1, 2))
        state = {"lam_X": new_X, "lam_T": new_T,
                 "multiplier_change_mean": float(np.mean(change[ok])) if ok.any() else float("nan"),
                 "primal_residual_mean": float(np.mean(residual[ok])) if ok.any() else float("nan")}
        ctx.cache[key] = state
        return state

    def summary(self, ctx, k: int) -> dict:
        s = self._state(ctx, k)
        return {"multiplier_change_mean": s["multiplier_change_mean"], "primal_residual_mean": s["primal_residual_mean"]}

    def should_stop(self, ctx, k: int) -> bool:
        if k + 1 >= self.gtl.max_iterations:
            return True
        if k == 0:
            return False
        now = self._state(ctx, k)
        if now["multiplier_change_mean"] <= self.gtl.admm_tol:
            return True
        return now["primal_residual_mean"] >= self._state(ctx, k - 1)["primal_residual_mean"]
