"""fatrop on the walking NLP's stage form against Ipopt + MUMPS on the transcription's, the same tasks.

    OMP_NUM_THREADS=1 python benchmarks/fatrop_walk.py --n 20 --seed 11 [--fatrop-options k=v ...]

Both solvers are built in this process from the same config (`configs/talos_walk.yaml`; fatrop with
`problem.solver.backend: fatrop` and its own options) and solve each task in turn, cold, so that both
see the same machine load. Per task: outcome, iterations, CPU s of the solving process, fatrop's own
split per iteration (search direction, Hessian, Jacobian), and how far fatrop's optimum is from
Ipopt's (max joint difference over the samples, relative cost). The summary gives the median CPU
ratio on the tasks both solved.

fatrop's linear algebra is BLASFEO's: the CasADi wheel ships a generic build (no AVX). A build for
this processor is loaded instead where it sits in the casadi package's folder (its soname); compare
by running the script once with each (docs/walking.md, "fatrop on the stage form").
"""
from __future__ import annotations

import argparse
import copy
import os

import numpy as np
import yaml


def _opts(pairs):
    return {k: yaml.safe_load(v) for k, v in (p.split("=", 1) for p in pairs)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/talos_walk.yaml")
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--fatrop-options", nargs="*", default=[], metavar="K=V")
    a = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from gtl_pipeline.problems.registry import make_problem

    base = yaml.safe_load(open(a.config))["problem"]
    sec = copy.deepcopy(base)
    sec.setdefault("solver", {}).update(backend="fatrop", options=_opts(a.fatrop_options))
    ipopt, fatrop = make_problem(base).build(), make_problem(sec).build()
    print(f"stage form: {fatrop.size}", flush=True)
    rows, ratio = [], []
    for i, tau in enumerate(ipopt.problem.task_space.sample(a.n, a.seed)):
        ra, rb = ipopt.solve(tau), fatrop.solve(tau)
        fs = fatrop._solvers[(False, None, None)].stats().get("fatrop", {})
        it = max(rb.iterations, 1)
        split = "/".join(f"{1e3 * fs.get(k, np.nan) / it:.1f}" for k in ("compute_sd_time", "eval_hess_time",
                                                                         "eval_jac_time"))
        both = ra.success and rb.success
        dq = np.abs(ra.X[:, :12] - rb.X[:, :12]).max() if both else np.nan
        dc = rb.cost / ra.cost - 1 if both else np.nan
        if both:
            ratio.append(ra.solve_time_s / rb.solve_time_s)
        rows.append((ra, rb))
        print(f"task {i:2d}: ipopt {ra.outcome:10s} {ra.iterations:4d} it {ra.solve_time_s:6.2f} s | fatrop "
              f"{rb.outcome:10s} {rb.iterations:4d} it {rb.solve_time_s:6.2f} s (ms/it sd/hess/jac {split}) | "
              f"max dq {dq:.1e} cost {dc:+.1e}", flush=True)
    n_a = sum(r[0].success for r in rows)
    n_b = sum(r[1].success for r in rows)
    n_bs = sum(r[1].outcome == "solved" for r in rows)
    both = [(ra, rb) for ra, rb in rows if ra.success and rb.success]
    print(f"\nsolved: ipopt {n_a}/{len(rows)}, fatrop {n_b}/{len(rows)} ({n_bs} to tol, the rest acceptable)")
    if both:
        med = lambda v: float(np.median(v))  # noqa: E731
        print(f"on the {len(both)} both solved: CPU s median ipopt {med([r[0].solve_time_s for r in both]):.2f}, "
              f"fatrop {med([r[1].solve_time_s for r in both]):.2f}; iterations {med([r[0].iterations for r in both]):.0f}"
              f" vs {med([r[1].iterations for r in both]):.0f}; ipopt / fatrop CPU median of ratios {med(ratio):.2f}x "
              f"({min(ratio):.2f}-{max(ratio):.2f})")


if __name__ == "__main__":
    main()
