"""What Ipopt's iteration budget costs in optima per CPU hour (a script, not a test).

    OMP_NUM_THREADS=1 python benchmarks/iteration_budget.py --n 260 --workers 2 --caps 100 150 200 300

Solves n sampled walking tasks once each, cold, single start, with the config's budget
(`problem.solver.options.max_iter`), and records per solve its status, iterations and CPU s. A
solve that fails runs to the budget (or to Ipopt's late infeasibility verdict), so a handful of
failures can cost more CPU than all the optima together. For each smaller cap it then re-solves the
failed tasks with that cap (measured, not extrapolated) and counts the optima the cap would lose
(successes that needed more iterations than the cap: iterations are deterministic for a given task
and start). Prints, per cap, optima, CPU s in all and CPU s per optimum, with the ratio against the
config's budget measured in the same run.
"""
from __future__ import annotations

import argparse
import copy
import os
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import yaml


def _solve(section: dict, taus: np.ndarray, max_iter: int | None) -> list[tuple[bool, int, float, str]]:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from gtl_pipeline.problems.registry import make_problem

    solver = make_problem(section).build()
    out = []
    for tau in taus:
        r = solver.solve(tau, max_iter=max_iter)
        out.append((bool(r.success), int(r.iterations), float(r.solve_time_s), str(r.status)))
    return out


def _pool(section, taus, max_iter, workers):
    parts = [p for p in np.array_split(np.asarray(taus), workers) if len(p)]
    with ProcessPoolExecutor(len(parts)) as ex:
        return [row for part in ex.map(_solve, [section] * len(parts), parts, [max_iter] * len(parts)) for row in part]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/talos_walk.yaml")
    ap.add_argument("--n", type=int, default=260)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--caps", type=int, nargs="+", default=[100, 150, 200, 300])
    a = ap.parse_args()
    from gtl_pipeline.problems.registry import make_problem

    section = copy.deepcopy(yaml.safe_load(open(a.config))["problem"])
    section.pop("multistart", None)  # one start per solve: the budget of a single Ipopt run
    budget = int((section.get("solver") or {}).get("options", {}).get("max_iter", 0)) or None
    taus = make_problem(section).task_space.sample(a.n, a.seed)
    rows = _pool(section, taus, None, a.workers)
    ok = np.array([r[0] for r in rows])
    its = np.array([r[1] for r in rows])
    cpu = np.array([r[2] for r in rows])
    statuses = {}
    for r in rows:
        if not r[0]:
            statuses[r[3]] = statuses.get(r[3], 0) + 1
    print(f"{a.n} tasks, budget {budget}: {ok.sum()} optima, iterations of the optima p50 {np.median(its[ok]):.0f}, "
          f"p99 {np.percentile(its[ok], 99):.0f}, max {its[ok].max()}; failures {statuses}")
    print(f"CPU s: optima {cpu[ok].sum():.1f}, failures {cpu[~ok].sum():.1f} "
          f"({100 * cpu[~ok].sum() / cpu.sum():.0f}% of all)")
    base = cpu.sum() / ok.sum()
    print("| max_iter | optima | lost | CPU s in all | CPU s per optimum | optima per CPU hour vs budget |")
    print("|---|---|---|---|---|---|")
    print(f"| {budget} (config) | {ok.sum()} | 0 | {cpu.sum():.1f} | {base:.3f} | 1.00x |")
    failed = taus[~ok]
    for cap in sorted(c for c in a.caps if budget is None or c < budget):
        lost = ok & (its > cap)
        refail = _pool(section, failed, cap, a.workers) if len(failed) else []
        regained = sum(r[0] for r in refail)  # a failed task cannot converge in fewer iterations; counted anyway
        n_opt = int(ok.sum() - lost.sum() + regained)
        capped_lost = sum(cpu[i] * cap / its[i] for i in np.flatnonzero(lost))
        total = cpu[ok & ~lost].sum() + capped_lost + sum(r[2] for r in refail)
        print(f"| {cap} | {n_opt} | {int(lost.sum())} | {total:.1f} | {total / n_opt:.3f} | {base / (total / n_opt):.2f}x |")
    print("(a lost optimum's capped run is charged cap/iterations of its time: the only extrapolated figure)")


if __name__ == "__main__":
    main()
