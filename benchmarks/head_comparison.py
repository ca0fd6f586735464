"""Consistent trajectories by construction: the spline head against the paper's deconvolution head.

    .venv/bin/python benchmarks/head_comparison.py --run RUN [--n-test 30] [--seeds 0 1 2]
        [--steps 3000] [--velocity-weight 1.0] [--out /tmp/head_comparison]

Both heads are trained on the same original optima (iteration 0 of RUN, a finished walking or
swing-up run), with the run's training section but `--steps` and the seed, and judged on fresh
test tasks (the config's evaluation seed; their originals are solved once and kept in OUT) by:
- the norm-inf error of the positions against the original optima (the metric channels);
- consistency: max over samples of |d q_pred / dt - v_pred| (central differences of the predicted
  positions, in the velocity unit), next to the same quantity for the optima themselves;
- the problem's validator on the raw predictions, every level, and the failing checks by count.
Training seeds give the spread; one solve seed (the run's). A script, not a test.
"""
from __future__ import annotations

import argparse
import collections
import json
import os
from pathlib import Path

import numpy as np


def _consistency(X: np.ndarray, T: np.ndarray, n_pos: int) -> np.ndarray:
    """max_t,c |dq/dt - v| per trajectory (central differences on the samples)."""
    L = X.shape[1]
    dt = (np.asarray(T, float) / (L - 1))[:, None, None]
    dq = np.gradient(X[:, :, :n_pos], axis=1) / dt
    return np.abs(dq - X[:, :, n_pos:2 * n_pos])[:, 2:-2].max(axis=(1, 2))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--run", required=True)
    ap.add_argument("--n-test", type=int, default=30)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--velocity-weight", type=float, default=1.0)
    ap.add_argument("--out", default="/tmp/head_comparison")
    a = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import dataclasses

    import torch

    from gtl_pipeline.config import load_config
    from gtl_pipeline.metrics import norm_inf_error
    from gtl_pipeline.problems.registry import get_bundle
    from gtl_pipeline.training import train
    from gtl_pipeline.validation.api import validate_batch
    from storage import RunDir

    torch.set_num_threads(1)
    rd = RunDir(a.run)
    cfg = load_config(Path(a.run) / "config.yaml")
    pb = cfg.make_problem()
    bundle = get_bundle(pb.name)
    ch = bundle.error_indices(pb)
    n_pos = pb.p // 2
    batch = rd.shards_of(0, "trajectories").read_trajectories()
    ok = batch.converged
    tau, X, T = batch.tau[ok], batch.X[ok], batch.T[ok]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    test_file = out / f"test_{pb.name}_{cfg.evaluation.seed}_{a.n_test}.npz"
    if test_file.exists():
        d = np.load(test_file)
        tt, Xt, Tt = d["tau"], d["X"], d["T"]
    else:
        solver = pb.build()
        tt = pb.task_space.sample(a.n_test, cfg.evaluation.seed)
        rs = [solver.solve(t) for t in tt]
        keep = np.array([r.success for r in rs])
        tt, Xt, Tt = tt[keep], np.stack([r.X for r in rs if r.success]), np.array([r.T for r in rs if r.success])
        np.savez(test_file, tau=tt, X=Xt, T=Tt)
    val = bundle.get_validator()
    print(f"{pb.name}: {len(tau)} training optima from {a.run}, {len(tt)} test tasks (seed {cfg.evaluation.seed}); "
          f"consistency of the test optima themselves: median {np.median(_consistency(Xt, Tt, n_pos)):.3g}")
    rows = []
    for head in ("deconv", "spline"):
        for seed in a.seeds:
            net_cfg = dataclasses.replace(cfg.network, head=head, **({"spline_intervals": int(pb.opts.get("knots", 20))}
                                                                     if head == "spline" else {}))
            tr_cfg = dataclasses.replace(cfg.training, steps=a.steps, seed=seed, num_threads=1,
                                         velocity_weight=a.velocity_weight)
            res = train(tau, X, T, tr_cfg, net_cfg, error_channels=ch, channel_weights=pb.channel_weights())
            Xp, Tp = res.net.predict(tt)
            e = norm_inf_error(Xp, Xt, ch)
            cons = _consistency(Xp, Tp, n_pos)
            row = {"head": head, "seed": seed, "median_vs_original": float(np.median(e)), "mean_vs_original": float(np.mean(e)),
                   "consistency_median": float(np.median(cons))}
            if val is not None:
                v = validate_batch(val, pb.task_space.names, tt, Xp, Tp, problem_config=dict(cfg.problem))
                row["levels"] = v["levels"]
                fails = collections.Counter(k for r in v["reports"] for k in r.get("failed", []))
                row["failing"] = dict(fails.most_common(6))
            rows.append(row)
            print(json.dumps(row), flush=True)
    print("\n| head | median vs original (mean over seeds +- spread) | consistency |dq/dt - v| | raw feasible (levels) |")
    print("|---|---|---|---|")
    for head in ("deconv", "spline"):
        rs = [r for r in rows if r["head"] == head]
        med = np.array([r["median_vs_original"] for r in rs])
        con = np.array([r["consistency_median"] for r in rs])
        lv = {k: np.mean([r["levels"][k] for r in rs]) for k in rs[0].get("levels", {})}
        print(f"| {head} | {med.mean():.4f} +- {med.std():.4f} | {con.mean():.3g} | "
              + ", ".join(f"{k} {100 * x:.0f}%" for k, x in lv.items()) + " |")
    (out / "rows.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
