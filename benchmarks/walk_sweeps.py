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
  pelvis_sway, the other parameters at the centre; ``--k`` > 1 solves each cell with the
  multi-start policy (best of k with the continuation rescue, problems/multistart.py; the
  neighbour start is the nearest cell this worker solved). The discontinuities are counted by
  `talos_walk/jumps.py: map_jumps` (the plain rule, adjacent cells > 0.01 rad norm-inf apart, and
  the jumps: differences the trend of the grid line does not explain). ``<out>/map2d.npz`` keeps
  the optima (joint positions per cell).
* Line (``--only line``): a fine 1-D sweep of ``--line-param`` over ``--line-range`` with
  ``--n-line`` values, the other map parameter at ``--line-at`` (the rest at the centre), same
  solves as the map: the paper's Fig. 4 analogue across a jump (the plain 0.01 rad rule applies at
  this spacing). Figure ``--figure-map``: the map (the stance ankle pitch at 20 % of the step per
  cell, jumps red, cells without an optimum grey) and, when ``<out>/line.jsonl`` exists, the sweep
  (the joint and time where its largest jump is), drawn by `talos_walk/figures.py:
  plot_jump_map`, `plot_jump_sweep` on given Axes.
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


def _init(section, k=1, start_iter=None):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from gtl_pipeline.problems.registry import make_problem

    pb = make_problem(section)
    _S["pb"], _S["solver"], _S["k"], _S["solved"], _S["start_iter"] = pb, pb.build(), k, [], start_iter


def _job(args):
    tag, i, tau = args
    statuses, reach = None, None
    if _S.get("k", 1) > 1:
        from gtl_pipeline.problems import multistart as ms

        r, m = ms.solve_multistart(_S["solver"], np.asarray(tau),
                                   {**ms.DEFAULTS, "k": _S["k"], "start_iter": _S["start_iter"]}, neighbours=_S["solved"])
        statuses, reach = m.statuses, m.reach
        if r.outcome in ("solved", "acceptable"):
            _S["solved"].append((np.asarray(tau, float), r.X, r.T))
    else:
        r = _S["solver"].solve(np.asarray(tau))
    pb = _S["pb"]
    ok = r.outcome in ("solved", "acceptable")  # not 'failed', not 'infeasible'
    q = r.X[:, :12] if ok else np.full((pb.L_T, 12), np.nan)
    s = np.linspace(0, 1, pb.L_T)
    j = pb.state_names.index(JOINT)
    q20 = float(np.interp(0.2, s, r.X[:, j])) if ok else float("nan")
    return {"tag": tag, "i": i, "tau": list(map(float, tau)), "ok": ok, "status": r.status, "outcome": r.outcome,
            "cpu": r.solve_time_s, "q20": q20, "q": q.tolist(), "cost": r.cost, "statuses": statuses, "reach": reach}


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
    ap.add_argument("--only", choices=["sens", "jumps", "map2d", "line"], default=None)
    ap.add_argument("--line-param", default="pelvis_sway", help="the parameter of the 1-D sweep (--only line)")
    ap.add_argument("--line-at", type=float, default=None, help="the other map parameter's value on the line")
    ap.add_argument("--line-range", type=float, nargs=2, default=None, help="the swept range (default: all of it)")
    ap.add_argument("--n-line", type=int, default=60)
    ap.add_argument("--grid", type=int, default=15, help="cells per axis of the duration x pelvis_sway map")
    ap.add_argument("--k", type=int, default=1, help="starts per solve (> 1: the multi-start policy)")
    ap.add_argument("--start-iter", type=int, default=None, help="iteration budget of each of the k starts (default: the solver's)")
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
    if a.only == "line":
        pl = names.index(a.line_param)
        other = names.index("duration" if a.line_param == "pelvis_sway" else "pelvis_sway")
        r0, r1 = a.line_range if a.line_range is not None else (lo[pl], hi[pl])
        for i, x in enumerate(np.linspace(r0, r1, a.n_line)):
            t = centre.copy()
            t[pl] = x
            if a.line_at is not None:
                t[other] = a.line_at
            jobs.append(("line", i, t))
    elif a.only == "map2d":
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
    if a.only not in ("sens", "map2d", "line"):
        for j, n in enumerate(sweeps["jumps"]):
            p = names.index(n)
            count = a.n_sweep if j == 0 or a.n_sweep_other is None else a.n_sweep_other
            for i, x in enumerate(np.linspace(lo[p], hi[p], count)):
                t = centre.copy()
                t[p] = x
                jobs.append((f"jump:{n}", i, t))
    os.makedirs(a.out, exist_ok=True)
    path = os.path.join(a.out, {"line": "line.jsonl", "map2d": "map2d.jsonl"}.get(a.only, "sweeps.jsonl"))
    if not a.summary_only:
        with open(path, "w") as f, ProcessPoolExecutor(a.workers, initializer=_init, initargs=(section, a.k, a.start_iter)) as ex:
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
    print(f"{len(res)} tasks ({'best of %d starts' % a.k if a.k > 1 else 'cold solves'}), {len(ok)} converged; "
          f"CPU s per task median {np.median([r['cpu'] for r in res]):.2f}")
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
    map2d = line = None
    if a.only in ("map2d", "line"):
        mp, lp = os.path.join(a.out, "map2d.jsonl"), os.path.join(a.out, "line.jsonl")
        map_rows = [json.loads(x) for x in open(mp)] if os.path.exists(mp) else None
        line_rows = [json.loads(x) for x in open(lp)] if os.path.exists(lp) else None
        map2d, line = _map_and_line(map_rows, line_rows, names, a.figure_map, a.out, a.line_param)
    json.dump({"map2d": map2d, "line": line, "sensitivity": out, "jumps": {k: {kk: vv for kk, vv in v.items() if kk in ("jumps", "max_adjacent", "median_adjacent", "failed")}
                                             for k, v in jumps.items()}}, open(os.path.join(a.out, f"summary_{a.only or 'all'}.json"), "w"), indent=1)


def _map_and_line(map_rows, line_rows, names, path, out_dir, line_param):
    """Discontinuities on the duration x pelvis_sway grid (jumps.map_jumps) and along the line
    (jumps.sweep_jumps), and the figure: the map and the sweep side by side (figures.py)."""
    from matplotlib.figure import Figure

    from gtl_pipeline.problems.talos_walk.figures import plot_jump_map, plot_jump_sweep
    from gtl_pipeline.problems.talos_walk.jumps import JUMP as THR
    from gtl_pipeline.problems.talos_walk.jumps import largest_change, map_jumps, sweep_jumps

    pd, ps = names.index("duration"), names.index("pelvis_sway")
    fig = Figure(figsize=(11.5 if line_rows else 6.4, 4.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, 2 if line_rows and map_rows else 1))
    summary_map = summary_line = None
    if map_rows:
        rows = sorted(map_rows, key=lambda r: r["i"])
        G = int(round(len(rows) ** 0.5))
        Q = np.array([np.asarray(r["q"], float) for r in rows]).reshape(G, G, *np.asarray(rows[0]["q"]).shape)
        d = np.array([r["tau"][pd] for r in rows]).reshape(G, G)[:, 0]
        w = np.array([r["tau"][ps] for r in rows]).reshape(G, G)[0, :]
        ok = np.array([r["ok"] for r in rows]).reshape(G, G)
        q20 = np.array([r["q20"] for r in rows]).reshape(G, G)
        outcome = np.array([r["outcome"] for r in rows]).reshape(G, G)
        np.savez_compressed(os.path.join(out_dir, "map2d.npz"), Q=Q.astype(np.float32), ok=ok, duration=d, sway=w,
                            outcome=outcome)
        mj = map_jumps(Q, ok, THR)
        print(f"\nmap duration x pelvis_sway ({G} x {G}, others at the centre): {int(ok.sum())}/{G * G} converged "
              f"({int((outcome == 'infeasible').sum())} infeasible); {mj['above_thr']} of {mj['pairs']} adjacent "
              f"pairs differ by > {THR} rad; jumps (not explained by the trend of their grid line): "
              f"{len(mj['jumps'])}; unresolved {len(mj['unresolved'])}")
        for i, j, i2, j2, dist, exc in sorted(mj["jumps"], key=lambda e: -e[4]):
            print(f"  duration {d[i]:.3f}-{d[i2]:.3f} s, sway {w[j]:.3f}-{w[j2]:.3f}: {dist:.3f} rad (excess {exc:.3f})")
        m = plot_jump_map(axes[0], d, w, np.degrees(q20), ok, mj["jumps"], mj["unresolved"])
        fig.colorbar(m, ax=axes[0], label=f"{JOINT} at 20 % of the step [deg]")
        axes[0].set_title(f"{G} x {G}: {len(mj['jumps'])} jumps (red), {len(mj['unresolved'])} unresolved "
                          f"(orange), no optimum grey", fontsize="small")
        summary_map = {"grid": G, "converged": int(ok.sum()), "infeasible": int((outcome == "infeasible").sum()),
                       "pairs": mj["pairs"], "above_thr": mj["above_thr"],
                       "jumps": [[float(d[i]), float(w[j]), float(d[i2]), float(w[j2]), dist, exc]
                                 for i, j, i2, j2, dist, exc in mj["jumps"]],
                       "unresolved": [[float(d[i]), float(w[j]), float(d[i2]), float(w[j2]), dist]
                                      for i, j, i2, j2, dist in mj["unresolved"]]}
    if line_rows:
        rows = sorted(line_rows, key=lambda r: r["i"])
        pl = names.index(line_param)
        x = np.array([r["tau"][pl] for r in rows])
        ok = np.array([r["ok"] for r in rows])
        Q = np.array([np.asarray(r["q"], float) for r in rows])
        sj = sweep_jumps(x, Q, ok, THR)
        if sj["jump_pairs"]:  # show the joint and time where the largest difference is
            a, b = sj["jump_pairs"][int(np.argmax(sj["jump_sizes"]))]
            ti, jn = largest_change(Q[a], Q[b])
        else:
            ti, jn = int(0.2 * (Q.shape[1] - 1)), names_joint_index()
        y = np.where(ok, np.degrees(Q[:, ti, jn]), np.nan)
        other = "duration" if line_param == "pelvis_sway" else "pelvis_sway"
        at = rows[0]["tau"][names.index(other)]
        print(f"\nline {line_param} ({len(rows)} values, {other} = {at:.3f}): {int(ok.sum())} converged, "
              f"{len(sj['jumps'])} pairs > {THR} rad; jumps by the trend rule at {np.round(sj['trend_jumps'], 4).tolist()} "
              f"(sizes {np.round(sj['trend_jump_sizes'], 3).tolist()}); adjacent median {sj['median_diff']:.2e}, "
              f"max {sj['max_diff']:.2e}")
        from gtl_pipeline.robots import LEG_JOINT_NAMES
        plot_jump_sweep(axes[-1], x, y, ok, sj["trend_jumps"], xlabel=line_param,
                        ylabel=f"{LEG_JOINT_NAMES[jn]} at {100 * ti / (Q.shape[1] - 1):.0f} % of the step [deg]")
        axes[-1].set_title(f"{other} = {at:.3f}: {len(sj['trend_jumps'])} jumps (dashed); {len(sj['jumps'])} of "
                           f"{len(sj['pairs'])} pairs > {THR} rad", fontsize="small")
        if map_rows:  # the line on the map
            if line_param == "pelvis_sway":
                axes[0].plot([x[0], x[-1]], [at, at], color="w", lw=0.8, ls=":")
            else:
                axes[0].plot([at, at], [x[0], x[-1]], color="w", lw=0.8, ls=":")
        summary_line = {"param": line_param, "at": {other: at}, "n": len(rows), "converged": int(ok.sum()),
                        "above_thr": len(sj["jumps"]), "pairs": len(sj["pairs"]), "jumps": sj["trend_jumps"],
                        "sizes": sj["trend_jump_sizes"], "median_adjacent": sj["median_diff"], "max_adjacent": sj["max_diff"],
                        "joint": LEG_JOINT_NAMES[jn], "sample": ti}
    fig.suptitle("talos_walk: best-of-k optima over duration x pelvis_sway (others at the centre)", fontsize="medium")
    fig.savefig(path, dpi=120)
    print(f"figure: {path}")
    return summary_map, summary_line


def names_joint_index() -> int:
    from gtl_pipeline.robots import LEG_JOINT_NAMES

    return list(LEG_JOINT_NAMES).index(JOINT)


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
