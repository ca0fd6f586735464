"""Speed, reliability, cost split and active set of the Talos walking NLP (a script, not a test).

    .venv/bin/python benchmarks/bench_walk.py [--n 1000] [--n-warm 200] [--workers 2]
        [--config configs/talos_walk.yaml] [--out /tmp/bench_walk] [--set key=value ...]
    .venv/bin/python benchmarks/bench_walk.py --levers --n 20   # every solver lever on the same tasks
    .venv/bin/python benchmarks/bench_walk.py --build-times     # NLP build: SX, compiled, from the cache
    .venv/bin/python benchmarks/bench_walk.py --counters --n 6  # Ipopt's function-evaluation timers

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
    for name, a, b in solver.tr.constraint_groups:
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
    fn = _S["solver"].tr.cost_terms_fn
    if r.success and fn is not None:
        from gtl_pipeline.problems.talos_walk.problem import COST_TERMS

        return dict(zip(COST_TERMS, np.asarray(fn(r.w, tau)).ravel().tolist()))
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


# ---------------------------------------------------------------------------------------------- levers
# Each lever: (name, problem-section overrides, start). start: 'cold' | 'pd' (primal-dual iterate of the
# neighbouring task's baseline solve) | 'samples' (the neighbour's samples, lifted: what a prediction
# gives) | 'samples_nolift' (the same with the base motion zeroed and a static-weight wrench, the
# earlier guess) | 'guided' (rho = 1 towards the neighbour's samples, started from them).
LEVERS = [
    ("baseline: SX interpreter, Ipopt, tol 1e-6", {"solver": {"codegen": "off"}}, "cold"),
    ("compiled per-block C, -O1", {"solver": {"codegen": "on", "codegen_flags": ["-O1"]}}, "cold"),
    ("compiled, -O0", {"solver": {"codegen": "on", "codegen_flags": ["-O0"]}}, "cold"),
    ("compiled, glibc's malloc thresholds (MUMPS' workspace handed back every iteration)",
     {"_env": {"GTL_MALLOC_DEFAULTS": "1"}}, "cold"),
    ("compiled, Ipopt budget max_iter 150 (a failing start stops sooner)", {"solver": {"options": {"max_iter": 150}}}, "cold"),
    ("compiled, linear solver SPRAL (instead of MUMPS)", {"solver": {"options": {"linear_solver": "spral"}}}, "cold"),
    ("compiled, cold guess from inverse kinematics (initial_guess: ik)", {"initial_guess": "ik"}, "cold"),
    ("compiled, tol 1e-4 / acceptable 1e-3", {"solver": {"options": {"tol": 1e-4, "acceptable_tol": 1e-3}}}, "cold"),
    ("compiled, mu_strategy adaptive", {"solver": {"options": {"mu_strategy": "adaptive"}}}, "cold"),
    ("compiled, MUMPS ordering AMD (mumps_pivot_order 0, not METIS)", {"solver": {"options": {"mumps_pivot_order": 0}}}, "cold"),
    ("compiled, MUMPS ordering QAMD (mumps_pivot_order 6)", {"solver": {"options": {"mumps_pivot_order": 6}}}, "cold"),
    ("compiled, L-BFGS Hessian (hessian_approximation limited-memory)",
     {"solver": {"options": {"hessian_approximation": "limited-memory", "max_iter": 1000}}}, "cold"),
    ("sqpmethod + osqp (SX)", {"solver": {"backend": "sqpmethod", "codegen": "off", "options": None}}, "cold"),
    # fatrop takes no user derivative functions (grad_f / jac_g / hess_lag): the SX graph
    ("fatrop (SX), structure_detection auto", {"solver": {"backend": "fatrop", "codegen": "off", "options": None}}, "cold"),
    ("warm: primal-dual iterate of a neighbour", {}, "pd"),
    ("warm: neighbour's samples, no lift (earlier guess)", {}, "samples_nolift"),
    ("warm: neighbour's samples, lifted", {}, "samples"),
    ("warm: neighbour's samples, lifted, mu_init 1e-3", {"solver": {"warm_mu_init": 1e-3}}, "samples"),
    ("guided rho=1 from the neighbour's samples (lifted)", {}, "guided"),
    ("guided rho=1 from the neighbour's samples, mu_init 1e-3", {"solver": {"warm_mu_init": 1e-3}}, "guided"),
]


def _merge(section: dict, over: dict) -> dict:
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in section.items()}
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            base = dict(out[k])
            for k2, v2 in v.items():  # None: drop the config's value (another backend's options)
                base[k2] = {**base.get(k2, {}), **v2} if isinstance(v2, dict) and isinstance(base.get(k2), dict) else v2
                if v2 is None and k2 == "options":
                    base[k2] = {}
            out[k] = base
        else:
            out[k] = v
    return out


def _lever_solves(section, start, taus, taus2, base_results, env=None):
    """Solve every task with one lever; returns per task (outcome, iterations, CPU s, X, validated).
    env: variables set in this (fresh) process before the solver is built."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.update(env or {})
    from gtl_pipeline.problems.registry import get_bundle, make_problem

    c0 = time.process_time()
    pb = make_problem(section)
    try:
        solver = pb.build()
    except Exception as exc:  # a backend that cannot take this NLP: recorded, not raised
        return {"error": f"{type(exc).__name__}: {str(exc).splitlines()[0][:160]}"}
    build = time.process_time() - c0
    val = get_bundle(section["name"]).get_validator()
    tol = val.tolerances(section)
    rows = []
    for i, tau in enumerate(taus):
        nb = base_results[i] if base_results else None
        if start == "cold":
            r, t = solver.solve(tau), tau
        elif nb is None or not nb.success:
            rows.append(None)
            continue
        else:
            t = taus2[i]
            if start == "pd":
                r = solver.solve(t, warm=nb, warm_duals=True)
            elif start in ("samples", "samples_nolift"):
                x0 = pb.guess_from_trajectory(t, nb.X, nb.T)
                if start == "samples_nolift":
                    V = pb.split_numeric(x0)
                    g0 = pb.split_numeric(pb.initial_guess(t))
                    x0 = pb._pack(V["q"], V["v"], V["a"], 0 * V["vb"], 0 * V["ab"], g0["f"], float(np.asarray(V["T"]).item()),
                                  V["vplus"].ravel(), V["lam"].ravel())
                r = solver.solve(t, x0=x0, start=start)
            else:  # guided
                r = solver.solve(t, Z_X=nb.X, Z_T=nb.T, rho=1.0, x0=pb.guess_from_trajectory(t, nb.X, nb.T))
        ok = r.success and val.check(pb.task_space.as_dict(t), r.X, r.T, r.U, r.extras, tol=tol).passed
        rows.append((r.outcome, r.iterations, r.solve_time_s, r.X, ok, r))
    return {"rows": rows, "build": build, "mode": solver.mode}


def elimination_counts(section: dict) -> dict:
    """The elimination lever, sized before building it: SX instructions of one knot's constraint
    Jacobian and Lagrangian Hessian with the base twist, base acceleration and stance wrench as
    variables (54 per knot, today's NLP) against those eliminated (36 per knot: the explicit
    functions of q, v, a that the samples use)."""
    import casadi as ca

    from gtl_pipeline.problems.registry import make_problem

    pb = make_problem(section)
    fns = pb._functions()
    q, v, a = ca.SX.sym("q", 12), ca.SX.sym("v", 12), ca.SX.sym("a", 12)
    vb, ab, f = ca.SX.sym("vb", 6), ca.SX.sym("ab", 6), ca.SX.sym("f", 6)
    nm = 9 if pb.gait16 else 3
    morph, grav = ca.SX.sym("m", nm), ca.SX.sym("g", 3)
    out = {}
    for name, z, c in (
            ("explicit (54 per knot)", ca.vertcat(q, v, a, vb, ab, f),
             ca.vertcat(*[ca.vec(x) for x in fns["knot"](q, v, a, vb, ab, f, morph, grav)[:4]])),
            ("eliminated (36 per knot)", ca.vertcat(q, v, a),
             ca.vertcat(*[ca.vec(x) for x in fns["sample"](q, v, a, morph, grav)[2:4]]))):
        lam = ca.SX.sym("lam", c.numel())
        u = c[-12:] if name.startswith("eliminated") else c[18:30]  # the joint torques (cost ||u||^2)
        H = ca.Function("H", [z, morph, grav, lam], [ca.triu(ca.hessian(ca.dot(lam, c) + ca.sumsqr(u), z)[0])])
        J = ca.Function("J", [z, morph, grav], [ca.jacobian(c, z)])
        out[name] = (J.n_instructions(), H.n_instructions())
    return out


def build_times(section: dict) -> None:
    """ProblemSolver build, wall and CPU s of the process (gcc runs in subprocesses: wall counts it),
    from an empty and then a filled compiled-code cache, at -O1 and -O0, and the SX NLP."""
    import tempfile

    from gtl_pipeline.problems.registry import make_problem

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    runs = [("SX interpreter", {"codegen": "off"}, None)]
    for flags in ("-O1", "-O0"):
        cache = tempfile.mkdtemp(prefix="gtl-codegen-")
        runs += [(f"compiled {flags}, empty cache", {"codegen": "on", "codegen_flags": [flags]}, cache),
                 (f"compiled {flags}, from the cache", {"codegen": "on", "codegen_flags": [flags]}, cache)]
    for name, solver, cache in runs:
        if cache is not None:
            os.environ["GTL_CODEGEN_CACHE"] = cache
        os.environ.pop("GTL_CODEGEN_FLAGS", None)
        pb = make_problem({**section, "solver": {**(section.get("solver") or {}), **solver}})
        c0, t0 = time.process_time(), time.perf_counter()
        pb.build()
        print(f"{name:32s} build {time.perf_counter() - t0:6.1f} s wall, {time.process_time() - c0:6.1f} CPU s of the process",
              flush=True)


def counters(section: dict, n: int, seed: int) -> None:
    """Ipopt's own timers (CasADi's t_proc_nlp_*) summed over n cold solves, SX against compiled:
    how much of a solve is function evaluation (the rest is Ipopt and the linear solver)."""
    from gtl_pipeline.problems.registry import make_problem

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    for mode in ("off", "on"):
        pb = make_problem({**section, "solver": {**(section.get("solver") or {}), "codegen": mode}})
        S = pb.build()
        tot, cpu = defaultdict(float), 0.0
        for tau in pb.task_space.sample(n, seed):
            r = S.solve(tau)
            cpu += r.solve_time_s
            for k, v in S._solver(False, None).stats().items():
                if k.startswith("t_proc_nlp"):
                    tot[k[7:]] += v
        fe = sum(tot.values())
        print(f"codegen {mode:3s}: {cpu / n:.3f} CPU s per solve, function evaluations {fe / n:.3f} s "
              f"({100 * fe / cpu:.0f}%: " + ", ".join(f"{k} {v / n:.3f}" for k, v in sorted(tot.items())) + ")")


def levers(section: dict, n: int, seed: int) -> None:
    """Every lever on the same n tasks (and the same neighbours), one process, one after the other:
    ratios of median CPU s against the baseline measured in this run."""
    from gtl_pipeline.problems.registry import make_problem

    ts = make_problem(section).task_space
    taus = ts.sample(n, seed)
    rng = np.random.default_rng(seed + 1)
    taus2 = np.clip(taus + 0.05 * (ts.high - ts.low) * rng.choice([-1, 1], taus.shape), ts.low, ts.high)
    base = None
    base_X = None
    table = []
    for name, over, start in LEVERS:
        env = over.get("_env")
        sec = _merge(section, {k: v for k, v in over.items() if k != "_env"})
        t0 = time.perf_counter()
        try:  # each lever in a fresh process: a backend that crashes (sqpmethod + osqp did) is recorded
            with ProcessPoolExecutor(1) as ex:
                res = ex.submit(_lever_solves, sec, start, taus, taus2, base, env).result()
        except Exception as exc:  # BrokenProcessPool
            res = {"error": f"the solving process died ({type(exc).__name__})"}
        if "error" in res:
            table.append((name, res["error"]))
            print(f"{name}: {res['error']}", flush=True)
            continue
        rows = res["rows"]
        if base is None:
            base = [r[5] for r in rows]
            base_X = {i: r[3] for i, r in enumerate(rows) if r[0] != "failed"}
        done = [r for r in rows if r is not None]
        ok = [r for r in done if r[0] != "failed"]
        cpu = np.array([r[2] for r in ok]) if ok else np.array([np.nan])
        it = np.array([r[1] for r in ok]) if ok else np.array([np.nan])
        # how far the returned point moves from the baseline's (the noise floor a solver change adds)
        dq = [np.abs(r[3][:, :12] - base_X[i][:, :12]).max() for i, r in enumerate(rows)
              if r is not None and r[0] != "failed" and i in base_X and start == "cold"]
        # optima per CPU hour: every solve's time, the failed ones' too, over the optima
        per_opt = sum(r[2] for r in done) / len(ok) if ok else float("nan")
        entry = dict(name=name, n=len(done), solved=len(ok), valid=sum(r[4] for r in done), median=float(np.median(cpu)),
                     per_optimum=per_opt,
                     p90=float(np.percentile(cpu, 90)), iters=float(np.median(it)), build=res["build"], mode=res["mode"],
                     dq=float(np.median(dq)) if dq else None, dq_max=float(np.max(dq)) if dq else None,
                     wall=time.perf_counter() - t0)
        table.append(entry)
        print(json.dumps(entry), flush=True)
    elim = elimination_counts(section)
    b, bo = table[0]["median"], table[0]["per_optimum"]
    print(f"\nlevers on {n} tasks (seed {seed}), one process, CPU s of the solving process; ratio = baseline median / median;"
          " per optimum = all solves' CPU s (failed ones too) / optima")
    print("| lever | solved | + validator | median CPU s | p90 | iterations | ratio | CPU s per optimum | ratio | build CPU s |"
          " max dq vs baseline (median / max) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for e in table:
        if isinstance(e, tuple):
            print(f"| {e[0]} | not run: {e[1]} | | | | | | | | | |")
            continue
        dq = f"{e['dq']:.1e} / {e['dq_max']:.1e}" if e["dq"] is not None else "-"
        print(f"| {e['name']} | {e['solved']}/{e['n']} | {e['valid']}/{e['n']} | {e['median']:.3f} | {e['p90']:.3f} | "
              f"{e['iters']:.0f} | {b / e['median']:.2f}x | {e['per_optimum']:.3f} | {bo / e['per_optimum']:.2f}x | "
              f"{e['build']:.1f} | {dq} |")
    print("\nelimination of base twist / acceleration / stance wrench (not built): SX instructions per knot")
    for k, (nj, nh) in elim.items():
        print(f"  {k:26s} constraint Jacobian {nj:>8,d}   Lagrangian Hessian {nh:>8,d}")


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
    ap.add_argument("--levers", action="store_true", help="the levers table on --n tasks (one process)")
    ap.add_argument("--build-times", action="store_true", help="NLP build: SX, compiled from an empty / filled cache")
    ap.add_argument("--counters", action="store_true", help="Ipopt's function-evaluation timers, SX vs compiled (--n tasks)")
    a = ap.parse_args()
    from gtl_pipeline.config import load_config

    cfg = load_config(a.config, {f"problem.{k}": yaml.safe_load(v) for k, v in (kv.split("=", 1) for kv in a.set)})
    section = cfg.problem
    if a.levers:
        levers(dict(section), a.n, a.seed)
        return
    if a.build_times:
        build_times(dict(section))
        return
    if a.counters:
        counters(dict(section), a.n, a.seed)
        return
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
