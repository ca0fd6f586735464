"""Held-out errors of a swing-up run split by distance to the switching surface theta0 = 0.

Where the swing direction flips, optimal solutions jump; that is where Regression averages two
branches and GTL should help. Reads what `gtl evaluate` stored. Usage:
    python benchmarks/swingup_switching_surface.py runs/swingup [--band 0.05]
"""
from __future__ import annotations

import argparse

import numpy as np

from gtl_pipeline.config import parse_config
from orchestrator.sampling import EVALUATION_ITERATION
from storage import RunDir

ap = argparse.ArgumentParser()
ap.add_argument("run_dir")
ap.add_argument("--band", type=float, default=0.05, help="|theta0| below this is 'near the switch' (rad)")
args = ap.parse_args()
rd = RunDir(args.run_dir)
problem = parse_config(rd.config()).make_problem()
orig = rd.evaluation_shards("originals", "trajectories", EVALUATION_ITERATION).read_trajectories()
orig = orig.select(np.argsort(orig.task_id))  # the order `gtl evaluate` used
th0 = np.abs(orig.tau[:, problem.task_space.names.index("initial_angle")])
errors = np.load(rd.evaluation_file("errors"))
near = th0 < args.band
print(f"{args.run_dir}: {near.sum()} of {len(th0)} held-out tasks within {args.band} rad of theta0 = 0")
print(f"{'model':<30} {'near: vs original':>18} {'vs guided':>10} {'far: vs original':>17} {'vs guided':>10}  (medians, rad)")
for model in dict.fromkeys(k.split("__")[0] for k in errors.files):
    eo, eg = errors[f"{model}__vs_original"], errors[f"{model}__vs_guided"]
    if not np.isfinite(eg).any():  # baselines: no guided solves
        eg = np.full_like(eo, np.nan)
    print(f"{model:<30} {np.nanmedian(eo[near]):>18.3f} {np.nanmedian(eg[near]):>10.3f} "
          f"{np.nanmedian(eo[~near]):>17.3f} {np.nanmedian(eg[~near]):>10.3f}")
