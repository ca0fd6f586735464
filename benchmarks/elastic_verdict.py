"""The elastic verdict of the multi-start (problem.multistart.elastic) on the walking problem's corner.

    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python benchmarks/elastic_verdict.py [--config configs/talos_walk.yaml]
        [--grid 4] [--duration 0.45 0.77] [--sway 0.0 0.22] [--controls 3] [--out FILE.json]

A grid of duration x pelvis_sway over the corner where the starts fail (README, "The walking
problem"), the other task parameters at the centre of the config's task space, and a few tasks that
converge (controls, solved first so that the grid has neighbours). Each task is solved by the config's
multi-start three times: elastic off (the config as it is), ``elastic: true`` (the elastic solve where
no start converged and the rule gives no verdict) and, where that ran none and no start converged,
``elastic: all`` (the elastic solve after the rule's own 'infeasible' too, for its number). The k
starts are the same in every mode (one memo of the solves, keyed by their inputs; their recorded CPU
is counted in every mode), and the neighbours are the optima of the off runs. Prints one row per task
and a summary: outcome off vs on, the minimum violation (scaled inf-norm, problems/elastic.py), the
violated constraint groups with their raw values, CPU s of the elastic step, and how many tasks
that ended 'failed' with the option off converge from the elastic point or become 'infeasible'.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import time

import numpy as np
import yaml


class MemoSolver:
    """The solver with its `solve` remembered by the call's inputs (the k starts of one task are the
    same in every mode); everything else is the wrapped solver's."""

    def __init__(self, solver):
        self._s, self._memo, self.hits = solver, {}, 0

    def __getattr__(self, name):
        return getattr(self._s, name)

    def solve(self, tau, x0=None, warm=None, warm_duals=False, start=None, max_iter=None, **kw):
        def dig(a):
            return None if a is None else hashlib.sha1(np.ascontiguousarray(a, float).tobytes()).hexdigest()

        key = (dig(tau), dig(x0), dig(getattr(warm, "w", None)), bool(warm_duals), start, max_iter,
               tuple(sorted(kw.items())))
        if key in self._memo:
            self.hits += 1
        else:
            self._memo[key] = self._s.solve(tau, x0=x0, warm=warm, warm_duals=warm_duals, start=start,
                                            max_iter=max_iter, **kw)
        return self._memo[key]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/talos_walk.yaml")
    ap.add_argument("--grid", type=int, default=4)
    ap.add_argument("--duration", type=float, nargs=2, default=[0.45, 0.77])
    ap.add_argument("--sway", type=float, nargs=2, default=[0.0, 0.22])
    ap.add_argument("--controls", type=int, default=3)
    ap.add_argument("--out", default=None, help="JSON file of the rows")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from gtl_pipeline.problems import elastic
    from gtl_pipeline.problems import multistart as ms
    from gtl_pipeline.problems.registry import make_problem

    load0, c_all = os.getloadavg(), time.process_time()
    section = yaml.safe_load(open(args.config))["problem"]
    spec = ms.parse(section.get("multistart") or True)
    pb = make_problem(section)
    c0 = time.process_time()
    base = pb.build()
    solver = MemoSolver(base)
    build_s = time.process_time() - c0
    c0 = time.process_time()
    ep = elastic.elastic_problem(solver)
    el_build_s = time.process_time() - c0
    ts = pb.task_space
    centre = dict(zip(ts.names, 0.5 * (ts.low + ts.high)))

    def tau_of(d, s):
        return np.array([{**centre, "duration": d, "pelvis_sway": s}[n] for n in ts.names])

    controls = [(centre["duration"], centre["pelvis_sway"]), (1.2, 0.4), (0.77, 0.3), (1.0, 0.1)][:args.controls]
    D = np.linspace(*args.duration, args.grid)[::-1]  # the easier (longer, wider-swayed) cells first
    S = np.linspace(*args.sway, args.grid)[::-1]
    cells = [("control", d, s) for d, s in controls] + [("grid", d, s) for d in D for s in S]
    print(f"# {args.config}: spec {json.dumps({k: spec[k] for k in ('k', 'infeasible', 'continuation', 'elastic_tol')})}; "
          f"build {build_s:.1f} CPU s, elastic NLP build {el_build_s:.2f} CPU s; load {load0}", flush=True)
    hdr = (f"{'kind':7s} {'dur':>5s} {'sway':>5s}  {'off':10s} {'on':10s} {'on:all':10s} {'violation':>9s}  "
           f"{'worst group (raw)':34s} {'#viol':>5s} {'el CPU':>6s} {'el it':>5s} {'CPU off':>7s} {'CPU on':>7s}  starts (on)")
    print(hdr, flush=True)
    neighbours, rows = [], []
    for kind, d, s in cells:
        tau = tau_of(d, s)
        off, m_off = ms.solve_multistart(solver, tau, {**spec, "elastic": False}, neighbours=neighbours)
        on, m_on = ms.solve_multistart(solver, tau, {**spec, "elastic": True}, neighbours=neighbours)
        m_all, all_ = m_on, on
        if m_on.elastic is None and m_on.converged == 0:
            all_, m_all = ms.solve_multistart(solver, tau, {**spec, "elastic": "all"}, neighbours=neighbours)
        if off.outcome in ("solved", "acceptable"):
            neighbours.append((tau, off.X, off.T))
        e = m_all.elastic
        check = None
        if kind == "control":  # the elastic solve on a task that converges, from its cold guess: ~0 expected
            check = elastic.solve_elastic(solver, tau)
            e = e if e is not None else check
        viol = [(g, e.raw[g]) for g in e.violated(spec["elastic_tol"])] if e is not None else []
        row = {"kind": kind, "duration": float(d), "pelvis_sway": float(s), "off": off.outcome, "on": on.outcome,
               "on_all": all_.outcome, "statuses_off": m_off.statuses, "starts_on": m_on.starts,
               "statuses_on": m_on.statuses, "cost_off": off.cost, "cost_on": on.cost,
               "violation": e.violation if e is not None else math.nan,
               "elastic_ran_in": "on" if m_on.elastic is not None else ("all" if m_all.elastic is not None else
                                                                       ("check" if check is not None else None)),
               "worst_group": e.worst_group if e is not None else None, "violated": viol,
               "groups_scaled": {g: v for g, v in (e.groups.items() if e is not None else []) if v > spec["elastic_tol"]},
               "elastic_cpu": e.solve_time_s if e is not None else math.nan,
               "elastic_iterations": e.iterations if e is not None else -1,
               "elastic_status": e.status if e is not None else None,
               "elastic_start": e.start if e is not None else None,
               "cpu_off": off.solve_time_s, "cpu_on": on.solve_time_s, "cpu_all": all_.solve_time_s}
        rows.append(row)
        worst = f"{e.worst_group} ({e.raw[e.worst_group]:.3g})" if e is not None and e.worst_group else "-"
        mark = {"all": "*", "check": "c"}.get(row["elastic_ran_in"], " ")
        print(f"{kind:7s} {d:5.3f} {s:5.3f}  {off.outcome:10s} {on.outcome:10s} {all_.outcome:10s} "
              f"{row['violation']:9.2e}{mark} {worst:34s} {len(viol):5d} {row['elastic_cpu']:6.2f} "
              f"{row['elastic_iterations']:5d} {off.solve_time_s:7.1f} {on.solve_time_s:7.1f}  "
              f"{','.join(x.split(':')[-1][:5] for x in m_on.starts)}", flush=True)
    conv = ("solved", "acceptable")
    failed = [r for r in rows if r["off"] == "failed"]
    ran = [r for r in rows if r["elastic_ran_in"] in ("on", "all")]
    summary = {
        "tasks": len(rows), "controls_unchanged": sum(r["off"] == r["on"] for r in rows if r["kind"] == "control"),
        "off": {o: sum(r["off"] == o for r in rows) for o in ("solved", "acceptable", "infeasible", "failed")},
        "on": {o: sum(r["on"] == o for r in rows) for o in ("solved", "acceptable", "infeasible", "failed")},
        "failed_off_to_converged_on": sum(r["on"] in conv for r in failed),
        "failed_off_to_infeasible_on": sum(r["on"] == "infeasible" for r in failed),
        "failed_off_still_failed_on": sum(r["on"] == "failed" for r in failed),
        "elastic_solves": len(ran), "elastic_cpu_median": float(np.median([r["elastic_cpu"] for r in ran])) if ran else None,
        "elastic_cpu_max": float(max(r["elastic_cpu"] for r in ran)) if ran else None,
        "violations": sorted(float(r["violation"]) for r in ran),
        "control_check_violations": [float(r["violation"]) for r in rows if r["elastic_ran_in"] == "check"],
        "worst_groups": sorted({r["worst_group"] for r in ran if r["worst_group"] and r["violation"] > spec["elastic_tol"]}),
        "policy_cpu_off": float(sum(r["cpu_off"] for r in rows)), "policy_cpu_on": float(sum(r["cpu_on"] for r in rows)),
        "process_cpu_s": time.process_time() - c_all, "memo_hits": solver.hits, "load_start": load0,
        "load_end": os.getloadavg(),
    }
    print("# violation marked *: from elastic: all (the rule said infeasible, so elastic: true ran none); "
          "c: a check on a control, from its cold guess (not part of the policy)")
    print("# " + json.dumps(summary))
    if args.out:
        with open(args.out, "w") as fh:
            json.dump({"rows": rows, "summary": summary}, fh, indent=1, default=float)


if __name__ == "__main__":
    main()
