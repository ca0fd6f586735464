"""Speed, reliability, cost split and active set of the Talos walking NLP (a script, not a test).

    .venv/bin/python benchmarks/bench_walk.py [--n 1000] [--n-warm 200] [--workers 2]
        [--config configs/talos_walk.yaml] [--out /tmp/bench_walk] [--set key=value ...]

Each worker process builds the NLP once, then for every task: a cold solve (problem.initial_guess)
and its Pinocchio validation (the bundle's validator, tolerances from the config); for the first
``--n-warm`` tasks also (a) a primal-dual warm start on a neighbouring task (tau moved by 5% of each
range) from that solution (`ProblemSolver`'s warm solver: warm_start_init_point, mu_init 1e-4,
adaptive mu) and (b) a primal-only start of the neighbouring task from the solution's *samples*
(`guess_from_trajectory(X, T)`: what a network prediction gives; default mu strategy). Times are
CPU seconds of the solving process (time.process_time). Per task it also records the cost split
(the problem's cost terms) and which inequality constraints / variable bounds are active.

Writes one JSON line per task to OUT/results.jsonl (partial results survive an interruption) and
prints the summary; ``--summary-only`` re-prints it from OUT.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import yaml

_S = {}
ACTIVE_TOL = 1e-5  # primal distance to the bound (relative to max(1, |bound|)) for "active"


def _init(section):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import casadi as ca

    from gtl_pipeline.problems.registry import get_bundle, make_problem

    c0, t0 = time.process_time(), time.perf_counter()
    pb = make_problem(section)
    solver = pb.build()
    _S["pb"], _S["solver"] = pb, solver
    _S["build"] = (time.process_time() - c0, time.perf_counter() - t0)
    _S["g_fn"] = ca.Function("g", [solver.tr.w, solver.P], [solver.tr.g])
    bundle = get_bundle(section["name"])
    val = bundle.get_validator()
    _S["val"] = val
    _S["tol"] = val.tolerances(section) if val is not None else None


def _validate(tau, r):
    if _S["val"] is None or not r.success:
        return None
    t = _S["pb"].task_space.as_dict(tau)
    rep = _S["val"].check(t, r.X, r.T, r.U, r.extras, tol=_S["tol"])
    return {"passed": bool(rep.passed), "failed": rep.failed_checks}


def _active_set(tau, r) -> list[str]:
    """Names of the constraint groups / variable bounds with at least one active entry."""
    pb, solver = _S["pb"], _S["solver"]
    lbw, ubw, lbg, ubg = solver.tr.bounds(tau)
    g = np.asarray(_S["g_fn"](r.w, solver.parameters(tau))).ravel()
    active = set()
    for name, a, b in getattr(pb, "constraint_groups", []):
        lo, hi, x = lbg[a:b], ubg[a:b], g[a:b]
        ineq = hi > lo
        with np.errstate(invalid="ignore"):
            near = ((np.isfinite(lo) & (np.abs(x - lo) <= ACTIVE_TOL * np.maximum(1, np.abs(lo)))) |
                    (np.isfinite(hi) & (np.abs(hi - x) <= ACTIVE_TOL * np.maximum(1, np.abs(hi)))))
        if np.any(ineq & near):
            active.add(name)
    # variable bounds: joint positions (stance knee apart), joint velocities
    if hasattr(pb, "PER_KNOT"):
        P, N = pb.PER_KNOT, pb.N
        w = r.w
        for k in range(N + 1):
            for j in range(24):
                i = k * P + j
                if ubw[i] > lbw[i] and (abs(w[i] - lbw[i]) <= ACTIVE_TOL or abs(ubw[i] - w[i]) <= ACTIVE_TOL):
                    if j < 12:
                        low = abs(w[i] - lbw[i]) <= ACTIVE_TOL
                        active.add("stance_knee_min" if (j == 3 and low) else f"joint_position_limit[{j}]")
                    else:
                        active.add(f"joint_velocity_limit[{j - 12}]")
        iT = (N + 1) * P
        if ubw[iT] > lbw[iT]:
            if abs(w[iT] - lbw[iT]) <= 1e-6:
                active.add("T_min")
            if abs(ubw[iT] - w[iT]) <= 1e-6:
                active.add("T_max")
    return sorted(active)


def _cost_split(tau, r):
    pb = _S["pb"]
    if r.success and hasattr(pb, "cost_terms_fn"):
        from gtl_pipeline.problems.talos_walk.problem import COST_TERMS

        return dict(zip(COST_TERMS, np.asarray(pb.cost_terms_fn(r.w, tau)).ravel().tolist()))
    return None


def _job(args):
    i, tau, tau2, do_warm = args
    s, pb = _S["solver"], _S["pb"]
    r = s.solve(tau)
    out = {"i": i, "tau": tau.tolist(), "cold": [r.status, r.iterations, r.solve_time_s, r.success],
           "cold_val": _validate(tau, r), "cost": r.cost, "T": r.T, "split": _cost_split(tau, r),
           "active": _active_set(tau, r) if r.success else None, "build": _S["build"], "size": s.size,
           "pid": os.getpid(), "load": os.getloadavg()[0]}
    if r.success and do_warm:
        r2 = s.solve(tau2, warm=r, warm_duals=True)
        out["warm"] = [r2.status, r2.iterations, r2.solve_time_s, r2.success]
        out["warm_val"] = _validate(tau2, r2)
        x0 = pb.guess_from_trajectory(tau2, r.X, r.T)
        r3 = s.solve(tau2, x0=x0, start="prediction")
        out["pred"] = [r3.status, r3.iterations, r3.solve_time_s, r3.success]
        out["pred_val"] = _validate(tau2, r3)
        if r2.success and r3.success:
            out["warm_pred_dx"] = float(np.abs(r2.X - r3.X).max())
    return out


def _stats(x):
    x = np.asarray(x, float)
    return f"median {np.median(x):.3f}  p90 {np.percentile(x, 90):.3f}  max {x.max():.3f}"


def summarize(res: list[dict], names: list[str]) -> None:
    r0 = res[0]
    builds = {r["pid"]: r["build"] for r in res}
    print(f"NLP size: {r0['size']}")
    print("build (per process): " + ", ".join(f"{c:.1f} CPU s / {w:.1f} s wall" for c, w in builds.values()))
    print(f"load average seen by the workers: median {np.median([r['load'] for r in res]):.1f}, "
          f"max {max(r['load'] for r in res):.1f} (2 cores)")
    for kind in ("cold", "warm", "pred"):
        rows = [r for r in res if kind in r]
        if not rows:
            continue
        ok = [r for r in rows if r[kind][3]]
        label = {"cold": "cold (problem.initial_guess)", "warm": "warm, primal + dual, neighbouring task",
                 "pred": "primal only, from the neighbour's samples (guess_from_trajectory, like a prediction)"}[kind]
        print(f"\n[{label}] {len(rows)} solves")
        print(f"  Ipopt success (optimal/acceptable): {len(ok)}/{len(rows)}"
              f"  ({sum(r[kind][0] == 'Solve_Succeeded' for r in rows)} optimal)")
        if ok:
            print(f"  solve CPU s: {_stats([r[kind][2] for r in ok])}")
            print(f"  iterations : {_stats([r[kind][1] for r in ok])}")
        vals = [r[kind + "_val"] for r in rows if r.get(kind + "_val")]
        if vals:
            npass = sum(v["passed"] for v in vals)
            print(f"  success = Ipopt + validation: {npass}/{len(rows)} ({100 * npass / len(rows):.1f} %)")
            failing = defaultdict(int)
            for v in vals:
                for k in v["failed"]:
                    failing[k] += 1
            for k, c in sorted(failing.items(), key=lambda kv: -kv[1]):
                print(f"    failing check {k}: {c} tasks")
        fails = defaultdict(int)
        for r in rows:
            if not r[kind][3]:
                fails[r[kind][0]] += 1
        for k, c in fails.items():
            print(f"    Ipopt {k}: {c}")
    d = [r["warm_pred_dx"] for r in res if "warm_pred_dx" in r]
    if d:
        print(f"  same optimum from both starts: max |X_warm - X_pred| median {np.median(d):.1e}, max {max(d):.1e}")
    splits = [r["split"] for r in res if r.get("split")]
    if splits:
        keys = list(splits[0])
        J = np.array([s["total"] for s in splits])
        med = int(np.argsort(J)[len(J) // 2])
        print(f"\ncost split (J = {np.median(J):.4g} median; share of J: median over tasks / at the median task):")
        for k in keys[:-1]:
            share = np.array([s[k] / s["total"] for s in splits])
            print(f"  {k:12s} {100 * np.median(share):6.2f} %  /  {100 * splits[med][k] / splits[med]['total']:6.2f} %"
                  f"   (max {100 * share.max():.2f} %)")
        reg = np.array([sum(s[k] for k in keys if k.endswith("_reg")) / s["total"] for s in splits])
        print(f"  regularisers together: median {100 * np.median(reg):.2f} %, max {100 * reg.max():.2f} %")
    act = [r["active"] for r in res if r.get("active") is not None]
    if act:
        cnt = defaultdict(int)
        for a in act:
            for k in a:
                cnt[k] += 1
        print(f"\nactive set over {len(act)} solved tasks (fraction of tasks with an active entry):")
        for k, c in sorted(cnt.items(), key=lambda kv: -kv[1]):
            print(f"  {k:40s} {c / len(act):6.1%}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default=os.path.join(os.path.dirname(__file__), "..", "configs", "talos_walk.yaml"))
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--n-warm", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="/tmp/bench_walk")
    ap.add_argument("--set", nargs="*", default=[], help="problem option overrides key=value (YAML values)")
    ap.add_argument("--summary-only", action="store_true")
    a = ap.parse_args()
    from gtl_pipeline.config import load_config

    cfg = load_config(a.config, {f"problem.{k}": yaml.safe_load(v) for k, v in (kv.split("=", 1) for kv in a.set)})
    section = cfg.problem
    ts = cfg.make_problem().task_space
    os.makedirs(a.out, exist_ok=True)
    path = os.path.join(a.out, "results.jsonl")
    if not a.summary_only:
        taus = ts.sample(a.n, a.seed)
        rng = np.random.default_rng(a.seed + 1)
        taus2 = np.clip(taus + 0.05 * (ts.high - ts.low) * rng.choice([-1, 1], taus.shape), ts.low, ts.high)
        if "T_min" in ts.names:  # keep T_min <= T_max after the move
            i, j = ts.names.index("T_min"), ts.names.index("T_max")
            taus2[:, i] = np.minimum(taus2[:, i], taus2[:, j])
        t0 = time.perf_counter()
        with open(path, "w") as f, ProcessPoolExecutor(a.workers, initializer=_init, initargs=(section,)) as ex:
            jobs = [(i, taus[i], taus2[i], i < a.n_warm) for i in range(a.n)]
            for r in ex.map(_job, jobs, chunksize=1):
                f.write(json.dumps(r) + "\n")
                f.flush()
        print(f"{section['name']}: {a.n} tasks, {a.workers} worker processes, wall {time.perf_counter() - t0:.0f} s")
    res = [json.loads(line) for line in open(path)]
    print(f"{len(res)} tasks in {path}; options {a.set or 'from the config'}")
    summarize(res, ts.names)


if __name__ == "__main__":
    main()
