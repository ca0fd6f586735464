"""Sensitivity of the walking optimum to each task parameter, and the map of jumps (paper Fig. 4).

    .venv/bin/python benchmarks/walk_sweeps.py [--config configs/talos_walk.yaml] [--out /tmp/walk_sweeps]
        [--n-sweep 200] [--n-sens 7] [--workers 2] [--figure docs/img/talos_walk_jumps.png]
        [--set key=value ...] [--only sens|jumps|map2d] [--grid 15] [--k 1] [--summary-only]

* Sensitivity: each parameter sweeps its range (``--n-sens`` values) with the others at the centre
  of the task space; per parameter the median (over the sweep) of ||X_q(tau) - X_q(centre)||_inf
  (the 12 joint positions, rad) and its maximum.
* Jumps: step length, duration (or T_min) and one morphology parameter (thigh length or scale)
  sweep their ranges with ``--n-sweep`` values, cold solves; the figure shows one ankle joint
  (leg_left_5_joint, the stance ankle pitch) at 20 % of the step; a jump is an adjacent difference
  > 0.01 rad.  Every solve is cold (the problem's initial guess), so a jump is a change of the
  optimum found, not a continuation artefact.
* Map (``--only map2d``, issue 16 item 4): a ``--grid`` x ``--grid`` grid over duration x
  pelvis_sway, the other parameters at the centre; a discontinuity is a pair of adjacent cells
  (along either axis) whose joint-position samples differ by > 0.01 rad (norm-inf). ``--k`` > 1
  solves each cell with the multi-start policy (best of k, problems/multistart.py) instead of one
  cold start. Figure ``--figure-map``: the stance ankle pitch at 20 % of the step per cell, the jumps
  as red edges, the cells without a converged optimum grey.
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


def _init(section, k=1):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from gtl_pipeline.problems.registry import make_problem

    pb = make_problem(section)
    _S["pb"], _S["solver"], _S["k"] = pb, pb.build(), k


def _job(args):
    tag, i, tau = args
    if _S.get("k", 1) > 1:
        from gtl_pipeline.problems import multistart as ms

        r, _ = ms.solve_multistart(_S["solver"], np.asarray(tau), {**ms.DEFAULTS, "k": _S["k"]})
    else:
        r = _S["solver"].solve(np.asarray(tau))
    pb = _S["pb"]
    ok = r.outcome in ("solved", "acceptable")  # not 'failed', not 'infeasible'
    q = r.X[:, :12] if ok else np.full((pb.L_T, 12), np.nan)
    s = np.linspace(0, 1, pb.L_T)
    j = pb.state_names.index(JOINT)
    q20 = float(np.interp(0.2, s, r.X[:, j])) if ok else float("nan")
    return {"tag": tag, "i": i, "tau": list(map(float, tau)), "ok": ok, "status": r.status, "outcome": r.outcome,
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
    ap.add_argument("--only", choices=["sens", "jumps", "map2d"], default=None)
    ap.add_argument("--grid", type=int, default=15, help="cells per axis of the duration x pelvis_sway map")
    ap.add_argument("--k", type=int, default=1, help="starts per solve (> 1: the multi-start policy)")
    ap.add_argument("--figure-map", default=os.path.join(os.path.dirname(__file__), "..", "docs", "img",
                                                         "talos_walk_map2d.png"))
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
    if a.only == "map2d":
        pd, ps = names.index("duration"), names.index("pelvis_sway")
        for i, d in enumerate(np.linspace(lo[pd], hi[pd], a.grid)):
            for j, w in enumerate(np.linspace(lo[ps], hi[ps], a.grid)):
                t = centre.copy()
                t[pd], t[ps] = d, w
                jobs.append(("map2d", i * a.grid + j, t))
    elif a.only != "jumps":
        jobs.append(("centre", 0, centre))
        for p, n in enumerate(names):
            for i, x in enumerate(np.linspace(lo[p], hi[p], a.n_sens)):
                t = centre.copy()
                t[p] = x
                jobs.append((f"sens:{n}", i, t))
    if a.only not in ("sens", "map2d"):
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
        with open(path, "w") as f, ProcessPoolExecutor(a.workers, initializer=_init, initargs=(section, a.k)) as ex:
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
    map2d = _map2d(by["map2d"], names, a.grid, a.figure_map, section) if "map2d" in by else None
    json.dump({"map2d": map2d, "sensitivity": out, "jumps": {k: {kk: vv for kk, vv in v.items() if kk in ("jumps", "max_adjacent", "median_adjacent", "failed")}
                                             for k, v in jumps.items()}}, open(os.path.join(a.out, "summary.json"), "w"), indent=1)


def _map2d(rows, names, G, path, section):
    """Discontinuities of the optima on the duration x pelvis_sway grid: adjacent cells > JUMP apart."""
    rows = sorted(rows, key=lambda r: r["i"])
    pd, ps = names.index("duration"), names.index("pelvis_sway")
    Q = np.array([np.asarray(r["q"], float) for r in rows]).reshape(G, G, *np.asarray(rows[0]["q"]).shape)
    d = np.array([r["tau"][pd] for r in rows]).reshape(G, G)[:, 0]
    w = np.array([r["tau"][ps] for r in rows]).reshape(G, G)[0, :]
    ok = np.array([r["ok"] for r in rows]).reshape(G, G)
    q20 = np.array([r["q20"] for r in rows]).reshape(G, G)
    edges = []  # ((i, j), (i2, j2), distance) of adjacent converged cells
    for i in range(G):
        for j in range(G):
            for i2, j2 in ((i + 1, j), (i, j + 1)):
                if i2 < G and j2 < G and ok[i, j] and ok[i2, j2]:
                    edges.append(((i, j), (i2, j2), float(np.max(np.abs(Q[i, j] - Q[i2, j2])))))
    jumps = [e for e in edges if e[2] > JUMP]
    print(f"\nmap duration x pelvis_sway ({G} x {G}, others at the centre): {int(ok.sum())}/{G * G} converged, "
          f"{len(jumps)} of {len(edges)} adjacent pairs differ by > {JUMP} rad (norm-inf of the joint positions)")
    for (i, j), (i2, j2), dist in sorted(jumps, key=lambda e: -e[2])[:10]:
        print(f"  duration {d[i]:.3f}-{d[i2]:.3f} s, sway {w[j]:.3f}-{w[j2]:.3f}: {dist:.3f} rad")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 5.0), layout="constrained")
    ax = fig.subplots()
    img = np.where(ok, np.degrees(q20), np.nan)
    m = ax.pcolormesh(w, d, img, shading="nearest", cmap="viridis")
    ax.set_facecolor("0.8")
    for (i, j), (i2, j2), _ in jumps:  # the edge between the two cells
        if i2 > i:
            y = 0.5 * (d[i] + d[i2])
            dw = 0.5 * (w[1] - w[0]) if G > 1 else 0.01
            ax.plot([w[j] - dw, w[j] + dw], [y, y], color="C3", lw=1.5)
        else:
            x = 0.5 * (w[j] + w[j2])
            dd = 0.5 * (d[1] - d[0]) if G > 1 else 0.01
            ax.plot([x, x], [d[i] - dd, d[i] + dd], color="C3", lw=1.5)
    fig.colorbar(m, ax=ax, label=f"{JOINT} at 20 % of the step [deg]")
    ax.set_xlabel("pelvis_sway")
    ax.set_ylabel("duration [s]")
    ax.set_title(f"talos_walk: {len(jumps)} jumps > {JUMP} rad (red), grey: no optimum", fontsize="small")
    fig.savefig(path, dpi=120)
    print(f"figure: {path}")
    return {"grid": G, "converged": int(ok.sum()), "pairs": len(edges), "jumps": len(jumps),
            "where": [[float(d[i]), float(w[j]), float(d[i2]), float(w[j2]), dist] for (i, j), (i2, j2), dist in jumps]}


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
