"""Sensitivity of the walking optimum to each task parameter, and the map of jumps (paper Fig. 4).

    .venv/bin/python benchmarks/walk_sweeps.py [--config configs/talos_walk.yaml] [--out /tmp/walk_sweeps]
        [--n-sweep 200] [--n-sens 7] [--workers 2] [--figure docs/img/talos_walk_jumps.png]
        [--set key=value ...] [--only sens|jumps] [--summary-only]

* Sensitivity: each parameter sweeps its range (``--n-sens`` values) with the others at the centre
  of the task space; per parameter the median (over the sweep) of ||X_q(tau) - X_q(centre)||_inf
  (the 12 joint positions, rad) and its maximum.
* Jumps: step length, duration (or T_min) and one morphology parameter (thigh length or scale)
  sweep their ranges with ``--n-sweep`` values, cold solves; the figure shows one ankle joint
  (leg_left_5_joint, the stance ankle pitch) at 20 % of the step; a jump is an adjacent difference
  > 0.01 rad.  Every solve is cold (the problem's initial guess), so a jump is a change of the
  optimum found, not a continuation artefact.
"""
from __future__ import annotations

import argparse
import json
import os
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import yaml

_S = {}
JOINT = "leg_left_5_joint"
JUMP = 0.01  # rad


def _init(section):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from gtl_pipeline.problems.registry import make_problem

    pb = make_problem(section)
    _S["pb"], _S["solver"] = pb, pb.build()


def _job(args):
    tag, i, tau = args
    r = _S["solver"].solve(np.asarray(tau))
    pb = _S["pb"]
    q = r.X[:, :12] if r.success else np.full((pb.L_T, 12), np.nan)
    s = np.linspace(0, 1, pb.L_T)
    j = pb.state_names.index(JOINT)
    q20 = float(np.interp(0.2, s, r.X[:, j])) if r.success else float("nan")
    return {"tag": tag, "i": i, "tau": list(map(float, tau)), "ok": bool(r.success), "status": r.status,
            "cpu": r.solve_time_s, "q20": q20, "q": q.tolist(), "cost": r.cost}


def _pick(names, *cands):
    for c in cands:
        if c in names:
            return c
    raise ValueError(f"none of {cands} in {names}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default=os.path.join(os.path.dirname(__file__), "..", "configs", "talos_walk.yaml"))
    ap.add_argument("--out", default="/tmp/walk_sweeps")
    ap.add_argument("--n-sweep", type=int, default=200, help="values of the step-length sweep")
    ap.add_argument("--n-sweep-other", type=int, default=None, help="values of the other two sweeps (default: --n-sweep)")
    ap.add_argument("--n-sens", type=int, default=7)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--figure", default=os.path.join(os.path.dirname(__file__), "..", "docs", "img", "talos_walk_jumps.png"))
    ap.add_argument("--set", nargs="*", default=[])
    ap.add_argument("--only", choices=["sens", "jumps"], default=None)
    ap.add_argument("--summary-only", action="store_true")
    a = ap.parse_args()
    from gtl_pipeline.config import load_config

    cfg = load_config(a.config, {f"problem.{k}": yaml.safe_load(v) for k, v in (kv.split("=", 1) for kv in a.set)})
    section = cfg.problem
    ts = cfg.make_problem().task_space
    names, lo, hi = ts.names, ts.low, ts.high
    centre = 0.5 * (lo + hi)
    sweeps = {"jumps": [_pick(names, "step_length"), _pick(names, "duration", "T_min"),
                        _pick(names, "thigh_length", "thigh_scale")]}
    jobs = []
    if a.only != "jumps":
        jobs.append(("centre", 0, centre))
        for p, n in enumerate(names):
            for i, x in enumerate(np.linspace(lo[p], hi[p], a.n_sens)):
                t = centre.copy()
                t[p] = x
                jobs.append((f"sens:{n}", i, t))
    if a.only != "sens":
        for j, n in enumerate(sweeps["jumps"]):
            p = names.index(n)
            count = a.n_sweep if j == 0 or a.n_sweep_other is None else a.n_sweep_other
            for i, x in enumerate(np.linspace(lo[p], hi[p], count)):
                t = centre.copy()
                t[p] = x
                jobs.append((f"jump:{n}", i, t))
    os.makedirs(a.out, exist_ok=True)
    path = os.path.join(a.out, "sweeps.jsonl")
    if not a.summary_only:
        with open(path, "w") as f, ProcessPoolExecutor(a.workers, initializer=_init, initargs=(section,)) as ex:
            for r in ex.map(_job, jobs, chunksize=2):
                f.write(json.dumps(r) + "\n")
                f.flush()
    res = [json.loads(line) for line in open(path)]
    by = {}
    for r in res:
        by.setdefault(r["tag"], []).append(r)
    for v in by.values():
        v.sort(key=lambda r: r["i"])
    ok = [r for r in res if r["ok"]]
    print(f"{len(res)} cold solves, {len(ok)} converged; CPU s median {np.median([r['cpu'] for r in ok]):.2f}")
    out = {}
    if "centre" in by:
        X0 = np.asarray(by["centre"][0]["q"])
        print("\nsensitivity: ||X_q(tau) - X_q(centre)||_inf [rad] over the sweep of each parameter (others at the centre)")
        print(f"  {'parameter':16s} {'range':>20s}  {'median':>8s} {'max':>8s}  converged")
        for p, n in enumerate(names):
            rows = by.get(f"sens:{n}", [])
            d = [float(np.nanmax(np.abs(np.asarray(r["q"]) - X0))) for r in rows if r["ok"]]
            out[n] = {"median": float(np.median(d)) if d else None, "max": float(max(d)) if d else None}
            print(f"  {n:16s} {f'[{lo[p]:.3g}, {hi[p]:.3g}]':>20s}  {np.median(d):8.4f} {max(d):8.4f}  "
                  f"{sum(r['ok'] for r in rows)}/{len(rows)}")
    jumps = {}
    tags = [t for t in by if t.startswith("jump:")]
    if tags:
        print(f"\njumps of {JOINT} at 20 % of the step (adjacent differences > {JUMP} rad):")
        for t in tags:
            rows = by[t]
            n = t.split(":", 1)[1]
            p = names.index(n)
            x = np.array([r["tau"][p] for r in rows])
            y = np.array([r["q20"] for r in rows])
            dy = np.abs(np.diff(y))
            where = [float(0.5 * (x[i] + x[i + 1])) for i in np.nonzero(dy > JUMP)[0]]
            jumps[n] = {"x": x.tolist(), "y": y.tolist(), "jumps": where, "max_adjacent": float(np.nanmax(dy)),
                        "median_adjacent": float(np.nanmedian(dy)), "failed": int(sum(not r["ok"] for r in rows))}
            print(f"  {n:14s} {len(rows)} values: {len(where)} jumps {np.round(where, 4).tolist()}; "
                  f"adjacent |dq| median {np.nanmedian(dy):.2e}, max {np.nanmax(dy):.2e}; failed {jumps[n]['failed']}")
        _figure(jumps, a.figure, section)
    json.dump({"sensitivity": out, "jumps": {k: {kk: vv for kk, vv in v.items() if kk in ("jumps", "max_adjacent", "median_adjacent", "failed")}
                                             for k, v in jumps.items()}}, open(os.path.join(a.out, "summary.json"), "w"), indent=1)


def _figure(jumps, path, section):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 3.4), layout="constrained")
    axes = fig.subplots(1, len(jumps))
    for ax, (n, d) in zip(np.atleast_1d(axes), jumps.items()):
        x, y = np.array(d["x"]), np.degrees(np.array(d["y"]))
        ax.plot(x, y, ".", ms=2.5, color="C0")
        for xj in d["jumps"]:
            ax.axvline(xj, color="C3", lw=0.8, ls="--")
        ax.set_xlabel(n)
        ax.set_title(f"{len(d['jumps'])} jumps > {JUMP} rad", fontsize="small")
    np.atleast_1d(axes)[0].set_ylabel(f"{JOINT} at 20 % of the step [deg]")
    fig.suptitle(f"talos_walk ({section.get('variant', 'energy')}): cold optima along one parameter, others at the centre",
                 fontsize="medium")
    fig.savefig(path, dpi=120)
    print(f"figure: {path}")


if __name__ == "__main__":
    main()
