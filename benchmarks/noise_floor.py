"""The noise floor of the learning targets: how far apart the solver puts "the" optimum of one task.

    .venv/bin/python benchmarks/noise_floor.py [--config configs/talos_walk.yaml] [--n 20] [--seed 10000]
        [--starts 4] [--set key=value ...]

A model cannot beat the spread of its own targets. For each of n tasks (by default the evaluation's
test seed: the tasks every error is reported on), the original problem is solved, with the pipeline's
solver settings, from k starts: the cold guess, the inverse-kinematics guess where the problem has
one, and the cold guess with its joint knots perturbed (2% of each joint's range, fixed seeds).
Printed per task set: the norm-inf distance (over the error metric's channels) of every other start's
optimum to the cold start's, and the cost spread, so a reported error can be read against it.
"""
from __future__ import annotations

import argparse
import os

import numpy as np
import yaml


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default=os.path.join(os.path.dirname(__file__), "..", "configs", "talos_walk.yaml"))
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--seed", type=int, default=None, help="task seed (default: the config's evaluation.seed)")
    ap.add_argument("--starts", type=int, default=4)
    ap.add_argument("--set", nargs="*", default=[], help="problem option overrides key=value (YAML values)")
    a = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from gtl_pipeline.config import load_config
    from gtl_pipeline.metrics import norm_inf_error
    from gtl_pipeline.problems.registry import get_bundle

    cfg = load_config(a.config, {f"problem.{k}": yaml.safe_load(v) for k, v in (kv.split("=", 1) for kv in a.set)})
    pb = cfg.make_problem()
    solver = pb.build()
    ch = get_bundle(pb.name).error_indices(pb)
    seed = cfg.evaluation.seed if a.seed is None else a.seed
    taus = pb.task_space.sample(a.n, seed)
    has_ik = "initial_guess" in (getattr(pb, "opts", None) or {})
    dists, costs, failed = [], [], 0
    for i, tau in enumerate(taus):
        ref = solver.solve(tau)
        if not ref.success:
            failed += 1
            continue
        starts = []
        if has_ik:
            import copy

            ik = copy.copy(pb)
            ik.opts = {**pb.opts, "initial_guess": "ik"}
            starts.append(("ik", ik.initial_guess(tau)))
        w0 = pb.initial_guess(tau)
        rng = np.random.default_rng(i)
        while len(starts) < a.starts - 1:
            w = w0.copy()
            w += 0.02 * rng.standard_normal(w.shape) * np.maximum(1e-3, np.abs(w0))  # relative jitter of every entry
            starts.append((f"perturbed{len(starts)}", w))
        for name, x0 in starts:
            r = solver.solve(tau, x0=x0, start=name)
            if r.success:
                dists.append(float(norm_inf_error(r.X[None], ref.X[None], ch)[0]))
                costs.append(abs(r.cost - ref.cost) / abs(ref.cost))
            else:
                failed += 1
    d, c = np.asarray(dists), np.asarray(costs)
    print(f"{pb.name}: {a.n} tasks (seed {seed}), {a.starts} starts each, solver {solver.size}")
    print(f"  distance of the other starts' optima to the cold start's (norm-inf, metric channels): "
          f"median {np.median(d):.2e}, p90 {np.percentile(d, 90):.2e}, max {d.max():.2e} ({len(d)} pairs)")
    print(f"  relative cost difference: median {np.median(c):.1e}, max {c.max():.1e}; "
          f"pairs above 0.01 rad: {(d > 0.01).mean():.0%}; failed solves: {failed}")


if __name__ == "__main__":
    main()
