"""Speed and reliability of the Talos walking NLP (a script, not a test).

    .venv/bin/python benchmarks/bench_walk.py [--n 100] [--workers 2] [--config configs/talos_walk.yaml]

Each worker process builds the NLP once, then for every task: a cold solve (problem.initial_guess),
Pinocchio validation (gtl_pipeline.validation.walking, if present), then a primal-dual warm start
(warm_start_init_point, small mu_init) on a neighbouring task (tau moved by 5% of each range) from
that solution. Times are CPU seconds of the solving process (time.process_time).
"""
from __future__ import annotations

import argparse
import os
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import yaml

_S = {}


def _init(section):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from gtl_pipeline.problems.registry import make_problem

    c0, t0 = time.process_time(), time.perf_counter()
    pb = make_problem(section)
    _S["pb"], _S["solver"] = pb, pb.build()
    _S["build"] = (time.process_time() - c0, time.perf_counter() - t0)
    try:
        from gtl_pipeline.validation.walking import ModelCache, validate_walking_trajectory

        _S["val"] = (ModelCache(), validate_walking_trajectory)
    except ImportError:
        _S["val"] = None


def _validate(tau, r):
    if _S["val"] is None or not r.success:
        return None, None
    cache, fn = _S["val"]
    t = _S["pb"].task_space.as_dict(tau)
    rep = fn(cache, t, r.X, r.T, r.U, r.extras)
    worst = max(rep.violations, key=lambda k: rep.violations[k] / max(rep.limits[k], 1e-300))
    return (bool(rep.passed), worst, float(rep.violations[worst]))


def _job(args):
    i, tau, tau2 = args
    s = _S["solver"]
    r = s.solve(tau)
    v = _validate(tau, r)
    out = {"i": i, "cold": (r.status, r.iterations, r.solve_time_s, r.success), "cold_val": v,
           "cost": r.cost, "T": r.T, "build": _S["build"], "size": s.size, "pid": os.getpid()}
    if r.success:
        r2 = s.solve(tau2, warm=r, warm_duals=True)
        out["warm"] = (r2.status, r2.iterations, r2.solve_time_s, r2.success)
        out["warm_val"] = _validate(tau2, r2)
    return out


def _stats(x):
    x = np.asarray(x, float)
    return f"median {np.median(x):.2f}  p90 {np.percentile(x, 90):.2f}  max {x.max():.2f}"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default=os.path.join(os.path.dirname(__file__), "..", "configs", "talos_walk.yaml"))
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    section = yaml.safe_load(open(a.config))["problem"]
    from gtl_pipeline.problems.registry import make_problem

    ts = make_problem(section).task_space
    taus = ts.sample(a.n, a.seed)
    rng = np.random.default_rng(a.seed + 1)
    taus2 = np.clip(taus + 0.05 * (ts.high - ts.low) * rng.choice([-1, 1], taus.shape), ts.low, ts.high)
    # keep T_min <= T_max after the move
    t0 = time.perf_counter()
    with ProcessPoolExecutor(a.workers, initializer=_init, initargs=(section,)) as ex:
        res = list(ex.map(_job, [(i, taus[i], taus2[i]) for i in range(a.n)], chunksize=1))
    wall = time.perf_counter() - t0
    r0 = res[0]
    builds = {r["pid"]: r["build"] for r in res}
    print(f"talos_walk: {a.n} tasks, {a.workers} worker processes, wall {wall:.0f} s")
    print(f"NLP size: {r0['size']}")
    print("build (per process): " + ", ".join(f"{c:.1f} CPU s / {w:.1f} s wall" for c, w in builds.values()))
    for kind in ("cold", "warm"):
        rows = [r for r in res if kind in r]
        ok = [r for r in rows if r[kind][3]]
        print(f"\n[{kind}] {len(rows)} solves")
        print(f"  Ipopt success (optimal/acceptable): {len(ok)}/{len(rows)}"
              f"  ({sum(r[kind][0] == 'Solve_Succeeded' for r in rows)} optimal)")
        if ok:
            print(f"  solve CPU s: {_stats([r[kind][2] for r in ok])}")
            print(f"  iterations : {_stats([r[kind][1] for r in ok])}")
        vals = [r[kind + "_val"] for r in rows if r.get(kind + "_val")]
        if vals:
            npass = sum(v[0] for v in vals)
            print(f"  success = Ipopt + Pinocchio validation (default tolerances): {npass}/{len(rows)}")
            worst = {}
            for v in vals:
                if not v[0]:
                    worst.setdefault(v[1], []).append(v[2])
            for k, x in worst.items():
                print(f"    failing check {k}: {len(x)} tasks, max {max(x):.3g}")
        else:
            print("  (validation module absent: Ipopt success only)")
    c = [r["cost"] for r in res if r["cold"][3]]
    print(f"\ncost J: median {np.median(c):.0f}; T at T_min in "
          f"{np.mean([abs(r['T'] - taus[r['i']][3]) < 1e-4 for r in res if r['cold'][3]]):.0%} of tasks")


if __name__ == "__main__":
    main()
