"""Two solver settings on the same walking tasks, interleaved in one process (a script, not a test).

    OMP_NUM_THREADS=1 python benchmarks/ab_solver.py --n 12 --b mumps_pivot_order=0 [--a mumps_pivot_order=5]

A and B are Ipopt options over the config's (`problem.solver.options`); `--b-drop-hessian KIND...`
gives B an inexact Newton matrix instead: the curvature of those block kinds' rows left out of the
Lagrangian Hessian (`problem.solver.drop_hessian`), their Jacobian exact. Every task is solved cold
by A then by B, so both see the same machine load. Prints per task the CPU s of each and how far
B's optimum is from A's (max joint-position difference), then the median of the per-task ratios:
a load-robust speed ratio where the levers table (one lever after the other) is not.
"""
from __future__ import annotations

import argparse
import copy
import os

import numpy as np
import yaml


def _opts(pairs):
    return {k: yaml.safe_load(v) for k, v in (p.split("=", 1) for p in pairs)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/talos_walk.yaml")
    ap.add_argument("--n", type=int, default=12)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--a", nargs="*", default=[], help="KEY=VALUE Ipopt options of A (default: the config's)")
    ap.add_argument("--b", nargs="*", default=[], help="KEY=VALUE Ipopt options of B")
    ap.add_argument("--b-drop-hessian", nargs="+", default=[], metavar="KIND",
                    help="block kinds whose rows' curvature B leaves out of the Hessian (e.g. walk_interior_dynamics)")
    a = ap.parse_args()
    if not a.b and not a.b_drop_hessian:
        ap.error("B needs --b options or --b-drop-hessian kinds")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from gtl_pipeline.problems.registry import make_problem

    base = yaml.safe_load(open(a.config))["problem"]
    solvers = {}
    for name, over in (("A", _opts(a.a)), ("B", _opts(a.b))):
        sec = copy.deepcopy(base)
        sec.setdefault("solver", {}).setdefault("options", {}).update(over)
        if name == "B" and a.b_drop_hessian:
            sec["solver"]["drop_hessian"] = list(a.b_drop_hessian)
        pb = make_problem(sec)
        solvers[name] = pb.build()
    T, ratio = {"A": [], "B": []}, []
    for i, tau in enumerate(pb.task_space.sample(a.n, a.seed)):
        res = {k: s.solve(tau) for k, s in solvers.items()}
        for k, r in res.items():
            T[k].append(r.solve_time_s if r.success else np.nan)
        ok = all(r.success for r in res.values())
        dq = np.abs(res["A"].X[:, :12] - res["B"].X[:, :12]).max() if ok else np.nan
        if ok:
            ratio.append(T["A"][-1] / T["B"][-1])
        print(f"task {i}: A {T['A'][-1]:.2f} s ({res['A'].iterations} it)  B {T['B'][-1]:.2f} s "
              f"({res['B'].iterations} it)  max dq {dq:.1e}", flush=True)
    print(f"A {a.a or 'config'} median {np.nanmedian(T['A']):.3f} CPU s; B {a.b + [f'drop_hessian={k}' for k in a.b_drop_hessian]} median {np.nanmedian(T['B']):.3f}; "
          f"A/B per task: median {np.median(ratio):.2f} (min {np.min(ratio):.2f}, max {np.max(ratio):.2f}) "
          f"over {len(ratio)} tasks both solved")


if __name__ == "__main__":
    main()
