"""Closed-loop walks in MuJoCo for several planners on the same task sequences (issue 17, item 3).

    python benchmarks/closed_loop.py compare --run-dir RUN [--walks 10 --steps 20 --seed 0
        --repair-iterations 5 --out results.json --cache DIR --mcap walk.mcap --png strip.png]
    python benchmarks/closed_loop.py fixture --config configs/talos_walk.yaml \
        --out tests/data/walk_centre_optimum.npz
    python benchmarks/closed_loop.py balance --config configs/talos_walk.yaml --walks 20 --steps 20 \
        --seed 0 --plans DIR [--solve-only] [--controller NAME=SPEC ...] [--out results.json]

compare: the optimum (each task solved cold by the run's problem), every recorded checkpoint of the
run (iteration 0 = Regression W^0, then the method's W^k: GTL-0 for a gtl0 run), the equal-data
Regression controls that `gtl evaluate` trained (the run's evaluation folder), and the latest
checkpoint's predictions (with --repair-controls the controls' too) repaired with at most K
iterations of the original NLP; one table row per
model (walks without a fall, tracking p95, CoP beyond the margin, speed ratio) and the JSON of every
walk. fixture: the optimum of the centre task on a flat floor (step_height = ground_slope = 0), in
the file format of `gtl plan --out`, with the model mass it was solved for (the tests' fixture).
balance: the optimum of each task (cold solves of the config's problem, kept in DIR: one .npz per
walk, data only (simulation/plan_store.py), so that a rerun or another controller re-simulates the very same plans) executed by several
controllers on the same walks: 'joint' (the joint tracker alone) and 'balance' (the tracker plus
simulation/balance.py with its default gains) unless --controller NAME=SPEC gives others, SPEC
'off', 'default' or 'key:value,...' over BalanceGains' fields. Prints every walk, one row per
controller with the fall-free count and its 95% Clopper-Pearson interval, and the walks on which
the controllers disagree or all fall (with whether the plan of the step it fell in converged).
--repeat-first executes each walk's first plan --steps times instead (the same solves, no task
change): what the controller does with one periodic plan; --first-only does so solving the first
tasks only. --by PARAM prints the falls against a task parameter of each walk's first task. --walk-plan fallback | full executes the
walks as simulation/walk_plan.py plans them from the same periodic optima (a failed solve replaced by
a continuation, the nearest solvable task or the previous step; 'full' adds transition steps where
the task changes; 'full-repeat' repeats the step before where a transition fails, instead of
blending in the new task's orbit), also kept in DIR; 'periodic' (default) executes the periodic optima as solved,
failed ones included (the earlier measurement). --replan measured | planned re-solves each step from
the measured joint state as it starts (simulation/replan.py; --replan-end orbit | free), and
--velocity-blend starts each step's velocity reference at the measured velocities
(simulation/walk.py); docs/simulation.md, "A replan from the measured state".
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def fixture(args) -> None:
    from gtl_pipeline.config import load_config
    from gtl_pipeline.simulation.model import SimModel, morphology_of
    from gtl_pipeline.simulation.tasks import FLAT_FLOOR

    pb = load_config(args.config).make_problem()
    names = list(pb.task_space.names)
    tau = 0.5 * (np.asarray(pb.task_space.low) + np.asarray(pb.task_space.high))
    for n, v in FLAT_FLOOR.items():
        if n in names:
            tau[names.index(n)] = v
    res = pb.build().solve(tau)
    task = dict(zip(names, tau.tolist()))
    mass = SimModel.build(morphology_of(task)).mass
    np.savez_compressed(args.out, X=res.X, T=res.T, U=res.U, tau=tau, param_names=np.array(names),
                        state_names=np.array(pb.state_names), control_names=np.array(pb.control_names),
                        extra_base_v=res.extras["base_v"], extra_base_q=res.extras["base_q"],
                        extra_stance_wrench=res.extras["stance_wrench"], model_mass=mass,
                        outcome=np.array(res.outcome))
    print(f"{args.out}: {res.outcome} in {res.iterations} iterations, T = {res.T:.3f} s, model mass {mass:.3f} kg")


def _row(name: str, summary: dict, extra: dict) -> str:
    def f(v, spec=".3g"):
        return "n/a" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)

    return (f"| {name} | {summary['no_fall']}/{summary['walks']} | {f(summary['steps_completed_median'], '.0f')} | "
            f"{f(summary['tracking_p95_rad_median'])} | {f(100 * summary['cop_outside_margin_median'], '.1f')}% | "
            f"{f(100 * summary['cop_at_edge_median'], '.1f')}% | {f(summary['speed_ratio_median'], '.3f')} | "
            f"{f(summary['speed_within_5pct'], '.2f')} | {extra.get('plans', '')} |")


class _Replay:
    """A cached walk's planned steps, handed out in order, with the source's execution policy."""

    def __init__(self, planned, src):
        self._it = iter(planned)
        self.allow_unconverged = bool(getattr(src, "allow_unconverged", True))

    def __call__(self, task):
        return next(self._it)


def compare(args) -> None:
    from gtl_pipeline.planner import Planner
    from gtl_pipeline.simulation.metrics import summarise
    from gtl_pipeline.simulation.runner import run_walk, walk_sequences
    from gtl_pipeline.simulation.sources import OptimumSource, PlannerSource, RepairedWalkSource
    from storage import RunDir

    args.lift_assist = _lift(args)  # the number, in the results' arguments
    rd = RunDir(Path(args.run_dir))
    rd.load()
    iterations = sorted({int(e["iteration"]) for e in rd.shards(kind="checkpoint").values()})
    first = Planner.load(args.run_dir, iteration=iterations[0], torch_threads=1)
    problem = first.problem
    seqs = walk_sequences(problem.task_space, args.walks, args.steps, args.seed,
                          vary=[v for v in args.vary.split(",") if v])
    for param in args.by or []:  # refused before anything is planned
        falls_by_task(param, [seq[0] for seq in seqs], {})
    method = str(rd.config().get("gtl", {}).get("method", "")) if hasattr(rd, "config") else ""
    method = {"gtl0": "GTL-0", "gtl": "full GTL", "regression": "Regression"}.get(method, method or "W")
    models = []
    if not args.no_optimum:
        models.append(("optimum", OptimumSource(problem)))
    for it in ([] if args.no_raw else iterations):
        p = first if it == iterations[0] else Planner.load(args.run_dir, iteration=it, torch_threads=1)
        label = "Regression W^0" if it == 0 else f"{method} W^{it}"
        models.append((label, PlannerSource(p, name=label)))
    last = Planner.load(args.run_dir, iteration=iterations[-1], torch_threads=1)
    # the equal-data, equal-training Regression controls that `gtl evaluate` trained (evaluation folder),
    # loaded with the run's own problem so that they can be repaired alike
    controls = []
    for path in sorted(rd.evaluation_dir().glob("control_regression_upto_*.pt")):
        ctrl = Planner.load(path, torch_threads=1)  # inside the run: its own config is the problem
        label = f"control ({path.stem.replace('control_regression_', '')})"
        if not args.no_raw:
            models.append((label, PlannerSource(ctrl, name=label)))
        controls.append((label, ctrl))
    repaired = [] if args.no_repair else [(f"W^{iterations[-1]}", last)] + (controls if args.repair_controls else [])
    for label, planner in repaired:
        if args.repair_walks:  # like the optimum's: fallbacks for failed repairs, transitions between tasks
            models.append((f"{label} repaired (K={args.repair_iterations}, walks planned)",
                           RepairedWalkSource(planner, repair_iterations=args.repair_iterations)))
        else:
            models.append((f"{label} repaired (K={args.repair_iterations})",
                           PlannerSource(planner, repair=True, repair_iterations=args.repair_iterations)))
    results, lines = {}, []
    t_all = time.perf_counter()
    for name, src in models:
        rows, cache = [], {}
        t0 = time.perf_counter()
        for i, seq in enumerate(seqs):
            planned = None
            if args.cache:
                import hashlib
                import re

                from gtl_pipeline.simulation.plan_store import save_walk

                tasks_key = hashlib.sha256(json.dumps(seq, sort_keys=True).encode()).hexdigest()[:16]
                cpath = Path(args.cache) / f"{re.sub(r'[^A-Za-z0-9]+', '_', name)}_{tasks_key}.npz"  # the tasks' digest
                if cpath.is_file():
                    planned = _load_plans(cpath, seq)["steps"]
                else:  # what run_walk would plan: the optimum's walk as a whole, a planner's step by step
                    planned = src.plan_walk(seq) if hasattr(src, "plan_walk") else [src(t) for t in seq]
                    cpath.parent.mkdir(parents=True, exist_ok=True)
                    save_walk(cpath, planned, tasks=seq)
            step_source = src if planned is None else _Replay(planned, src)
            log, m, sim = run_walk(seq, step_source, sim_cache=cache, balance=None if args.balance == "off" else _gains(args.balance),
                                   lift_assist=args.lift_assist)
            m["walk"] = i
            rows.append(m)
            if i == 0 and args.mcap and name == "optimum":
                from gtl_pipeline.simulation.recording import write_walk

                write_walk(args.mcap, log, sim, m)
            if i == 0 and args.png and name == "optimum":
                from gtl_pipeline.simulation.render import write_strip

                print("strip:", write_strip(args.png, sim, log, title=f"optimum, walk 0 of seed {args.seed}: "
                                            f"{m['steps_completed']} steps, {'fell' if m['fell'] else 'no fall'}"))
        s = summarise(rows)
        extra = {"plan_cpu_s_median": float(np.median(src.cpu_s)) if src.cpu_s else None,
                 "wall_s": time.perf_counter() - t0}
        conv = getattr(src, "converged", None)
        plans = [c for r in rows for c in r["plans_converged"]]
        if plans and all(c is not None for c in plans):
            extra["plans"] = f"{sum(plans)}/{len(plans)} converged"
        elif conv:
            extra["plans"] = f"{sum(conv)}/{len(conv)} converged"
        results[name] = {"summary": s, "walks": rows, **extra}
        lines.append(_row(name, s, extra))
        print(lines[-1], f"({extra['wall_s']:.0f} s)", flush=True)
    head = ("| model | walks without a fall | steps completed (median) | tracking p95 [rad] (median) | "
            "CoP beyond the 2 cm margin (median) | CoP at the edge (median) | speed ratio (median) | "
            "walks within 5% of the speed | plans |\n|---|---|---|---|---|---|---|---|---|")
    print(head)
    print("\n".join(lines))
    for param in args.by or []:
        print(falls_by_task(param, [seq[0] for seq in seqs], results))
    print(f"total {time.perf_counter() - t_all:.0f} s; load {os.getloadavg()}")
    if args.out:
        _write_results(args, results, [seq[0] for seq in seqs])


def _write_results(args, results: dict, first_tasks: list[dict]) -> None:
    """args.out: the arguments and every walk's metrics, each beside its walk's first task (the task
    parameters that do not vary); non-finite numbers as null."""
    for r in results.values():
        for row, task in zip(r["walks"], first_tasks):
            row["task"] = dict(task)
    Path(args.out).write_text(json.dumps({"args": vars(args), "results": results}, indent=1,
                                         default=lambda o: None if isinstance(o, float) and not math.isfinite(o)
                                         else str(o)))


def _lift(args) -> float:
    from gtl_pipeline.simulation.walk import DEFAULT_LIFT_ASSIST

    return DEFAULT_LIFT_ASSIST if args.lift_assist is None else float(args.lift_assist)


def _gains(spec: str):
    from gtl_pipeline.simulation.balance import BalanceGains

    if spec == "off":
        return BalanceGains.off()
    if spec in ("", "default"):
        return BalanceGains()
    kw = {}
    for part in spec.split(","):
        k, v = part.split(":")
        kw[k.strip()] = float(v)
    return BalanceGains(**kw)


def planned_walks(config: str, walks: int, steps: int, seed: int, plans_dir: Path, vary: str = "step_length,duration",
                  log=print) -> list[dict]:
    """The optimum's plans of each walk (solved once, kept in plans_dir): [{tasks, steps, cpu_s}]."""
    from gtl_pipeline.config import load_config
    from gtl_pipeline.simulation.plan_store import save_walk
    from gtl_pipeline.simulation.runner import walk_sequences
    from gtl_pipeline.simulation.sources import OptimumSource

    problem = load_config(config).make_problem()
    seqs = walk_sequences(problem.task_space, walks, steps, seed, vary=[v for v in vary.split(",") if v])
    plans_dir.mkdir(parents=True, exist_ok=True)
    src, out = None, []
    for i, seq in enumerate(seqs):
        f = plans_dir / f"walk_seed{seed}_{i:03d}_steps{steps}.npz"
        if f.is_file():
            rec = _load_plans(f, seq, "(another config or --vary?)")
        else:
            src = src or OptimumSource(problem)
            t0, n0 = time.perf_counter(), len(src.cpu_s)
            planned = [src(t) for t in seq]
            rec = {"tasks": seq, "steps": planned, "cpu_s": src.cpu_s[n0:]}
            save_walk(f, planned, tasks=seq, cpu_s=rec["cpu_s"])
            log(f"walk {i}: planned {sum(bool(s.converged) for s in planned)}/{len(planned)} converged, "
                f"{time.perf_counter() - t0:.0f} s wall, load {os.getloadavg()[0]:.1f}", flush=True)
        out.append(rec)
    return out


def walk_plans(config: str, recs: list[dict], seed: int, plans_dir: Path, mode: str, log=print) -> list[dict]:
    """Each walk's executed steps by simulation/walk_plan.py from its cached periodic optima (mode
    'fallback': failed solves replaced; 'full': and transition steps), kept in plans_dir too."""
    from gtl_pipeline.config import load_config
    from gtl_pipeline.simulation.plan_store import save_walk
    from gtl_pipeline.simulation.walk_plan import WalkPlanner, plan_summary

    wp, out = None, []
    for i, rec in enumerate(recs):
        f = plans_dir / f"walkplan_{mode}_seed{seed}_{i:03d}_steps{len(rec['tasks'])}.npz"
        if f.is_file():
            new = _load_plans(f, rec["tasks"])
        else:
            periodic = rec["steps"]
            fb = plans_dir / f"walkplan_fallback_seed{seed}_{i:03d}_steps{len(rec['tasks'])}.npz"
            if mode == "full" and fb.is_file():  # the fallbacks are the same (they follow the periodic steps)
                periodic = _load_plans(fb, rec["tasks"])["steps"]
            full = f"walkplan_full_seed{seed}_{i:03d}_steps{len(rec['tasks'])}.npz"
            if mode == "full-repeat" and (plans_dir / full).is_file():
                kept = _load_plans(plans_dir / full, rec["tasks"])
                if not any("transition failed" in (st.fallback or "") for st in kept["steps"]):
                    out.append(kept)  # no failed transition: the same plan (the solves are deterministic)
                    continue
            wp = wp or WalkPlanner(load_config(config).make_problem(), fallback=True, transitions=mode != "fallback",
                                   failed_transition="repeat" if mode == "full-repeat" else "blend")
            t0, c0, n0 = time.perf_counter(), time.process_time(), len(wp.cpu_s)
            steps = wp.plan_walk(rec["tasks"], periodic=periodic)
            new = {"tasks": rec["tasks"], "steps": steps, "cpu_s": wp.cpu_s[n0:], "summary": plan_summary(steps)}
            save_walk(f, steps, tasks=new["tasks"], cpu_s=new["cpu_s"], summary=new["summary"])
            log(f"walk {i}: {mode} plan {new['summary']}, {sum(new['cpu_s']):.1f} solver CPU s "
                f"({time.process_time() - c0:.1f} CPU s, {time.perf_counter() - t0:.0f} s wall), "
                f"load {os.getloadavg()[0]:.1f}", flush=True)
        out.append(new)
    return out


def _load_plans(path: Path, tasks, hint: str = "") -> dict:
    """A kept walk (simulation/plan_store.py: data only), refused with one line if it is not one or
    holds another walk's tasks."""
    from gtl_pipeline.simulation.plan_store import PlanStoreError, load_walk

    try:
        rec = load_walk(path)
    except PlanStoreError as exc:
        print(f"{exc}: remove it", file=sys.stderr)
        raise SystemExit(2) from None
    if rec.get("tasks") != tasks:
        print(f"{path}: its tasks are not this walk's {hint}: remove it".replace(" :", ":"), file=sys.stderr)
        raise SystemExit(2)
    return rec


def falls_by_task(param: str, first_tasks: list[dict], results: dict) -> str:
    """Falls against one task parameter of each walk's first task: the walks in the order of that
    parameter ('.' walked, 'F' fell) and the fall-free count below and from its median on, per controller."""
    if not first_tasks or param not in first_tasks[0]:
        known = ", ".join(first_tasks[0]) if first_tasks else "none"
        print(f"--by {param}: not a task parameter (known: {known})", file=sys.stderr)
        raise SystemExit(2)
    vals = np.array([t[param] for t in first_tasks], float)
    order, med = np.argsort(vals, kind="stable"), float(np.median(vals))
    lines = [f"by {param} (first task of each walk; median {med:.3f}): values "
             + " ".join(f"{vals[i]:.3f}" for i in order)]
    for name, r in results.items():
        fell = np.array([w["fell"] for w in r["walks"]])
        low, high = vals < med, vals >= med
        lines.append(f"  {name}: {''.join('F' if fell[i] else '.' for i in order)}   walked {int((~fell & low).sum())}/"
                     f"{int(low.sum())} below {med:.3f}, {int((~fell & high).sum())}/{int(high.sum())} from it on")
    return "\n".join(lines)


def _plan_note(steps) -> str:
    fb = [f"{k}:{s.fallback}" for k, s in enumerate(steps) if s.fallback]
    tr = sum(bool(s.transition) for s in steps)
    return (f"; transitions {tr}" if tr else "") + (f"; fallbacks {', '.join(fb)}" if fb else "")


def _replan_note(r) -> str:
    if not r:
        return ""
    return (f"; replanned {r['converged']}/{r['calls']} ({r['cpu_s_median']:.2f} CPU s median, start off the plan "
            f"by {r['dq_start_median']:.3f} rad / {r['dv_start_median']:.3f} rad/s median"
            f"{', end free ' + str(r['end_free']) if r['end_free'] else ''}"
            f"{', kept (orbit not known) ' + str(r['kept_end_unknown']) if r.get('kept_end_unknown') else ''})"
            if r["calls"] else "; replanned 0")


def balance(args) -> None:
    from gtl_pipeline.simulation.balance import BalanceFeedback
    from gtl_pipeline.simulation.metrics import summarise, walk_metrics
    from gtl_pipeline.simulation.model import SimModel, morphology_of
    from gtl_pipeline.simulation.walk import simulate_walk

    args.lift_assist = _lift(args)  # the number, in the results' arguments
    if args.first_only:  # each walk's first task only (it does not depend on --steps), repeated below
        if args.walk_plan != "periodic":
            print("--first-only plans one task per walk: --walk-plan must be periodic", file=sys.stderr)
            raise SystemExit(2)
        args.repeat_first = True
        recs = [dict(r, steps=r["steps"] * args.steps, tasks=r["tasks"] * args.steps)
                for r in planned_walks(args.config, args.walks, 1, args.seed, Path(args.plans), args.vary)]
    else:
        recs = planned_walks(args.config, args.walks, args.steps, args.seed, Path(args.plans), args.vary)
    if args.walk_plan != "periodic":
        recs = walk_plans(args.config, recs, args.seed, Path(args.plans), args.walk_plan)
    for param in args.by or []:  # refused before anything is simulated
        falls_by_task(param, [r["tasks"][0] for r in recs], {})
    if args.solve_only:
        return
    if args.repeat_first:  # each walk's first plan, repeated: the same solves, no task change
        recs = [dict(r, steps=[r["steps"][0]] * len(r["steps"]), tasks=[r["tasks"][0]] * len(r["tasks"])) for r in recs]
    ctrls = [c.split("=", 1) for c in (args.controller or ["joint=off", "balance=default"])]
    solver = None
    if args.replan != "off":
        from gtl_pipeline.config import load_config
        from gtl_pipeline.simulation.replan import StateReplanner

        replan_problem = load_config(args.config).make_problem()
        solver = replan_problem.build()
    results, t_all = {}, time.perf_counter()
    for name, spec in ctrls:
        gains = _gains(spec)
        rows = []
        for i, rec in enumerate(recs):
            sim = SimModel.build(morphology_of(rec["tasks"][0]))
            c0 = time.process_time()
            rp = None if solver is None else StateReplanner(replan_problem, rec["steps"], velocity=args.replan,
                                                            end=args.replan_end, max_iter=args.replan_iter,
                                                            solver=solver)
            log = simulate_walk(sim, rec["steps"], balance=BalanceFeedback(sim, gains),
                                execute_unconverged=args.walk_plan == "periodic", replan=rp,
                                velocity_blend=args.velocity_blend, lift_assist=args.lift_assist)
            m = walk_metrics(log)
            if rp is not None:
                m["replan"] = rp.summary()
            m.update(walk=i, steps_planned=len(rec["steps"]), sim_cpu_s=time.process_time() - c0,
                     plans_converged=sum(bool(s.converged) for s in rec["steps"]),
                     plans_fallback=[s.fallback for s in rec["steps"]],
                     plans_transition=sum(bool(s.transition) for s in rec["steps"]),
                     fell_in_step_converged=(bool(rec["steps"][m["steps_completed"]].converged)
                                             if m["fell"] and m["steps_completed"] < len(rec["steps"]) else None))
            rows.append(m)
            print(f"{name} walk {i}: {'FELL in step ' + str(m['steps_completed'] + 1) if m['fell'] else 'walked'}; "
                  f"tracking p95 {m['tracking_p95_rad']:.4f} rad (servo {m['servo_p95_rad']:.4f}, correction "
                  f"{m['correction_p95_rad']:.4f}); CoP at the edge {100 * m['cop_at_edge']:.1f}%; trailing sole's load "
                  f"{m['trailing_load_max']:.2f} (step {m['trailing_load_worst_step']}); speed ratio "
                  f"{m['speed_ratio']:.3f}; plans converged {m['plans_converged']}/{len(rec['steps'])}"
                  f"{_plan_note(rec['steps'])}{_replan_note(m.get('replan'))}", flush=True)
        results[name] = {"spec": spec, "gains": vars(gains), "summary": summarise(rows), "walks": rows}
    print(f"\n| controller | walks without a fall | 95% interval | tracking p95 vs plan [rad] (median) | "
          "servo p95 [rad] | correction p95 [rad] | CoP at the edge (median) | speed ratio (median) | "
          "walks within 5% |\n|---|---|---|---|---|---|---|---|---|")
    for name, r in results.items():
        s, w = r["summary"], r["walks"]
        lo, hi = s["no_fall_interval_95"]
        print(f"| {name} | {s['no_fall']}/{s['walks']} | {lo:.2f}-{hi:.2f} | {s['tracking_p95_rad_median']:.4f} | "
              f"{np.median([x['servo_p95_rad'] for x in w]):.4f} | {s['correction_p95_rad_median']:.4f} | "
              f"{100 * s['cop_at_edge_median']:.1f}% | {s['speed_ratio_median']:.3f} | {s['speed_within_5pct']:.2f} |")
    names = list(results)
    for i in range(len(recs)):
        falls = {n: results[n]["walks"][i]["fell"] for n in names}
        if len(set(falls.values())) > 1 or all(falls.values()):
            print(f"walk {i}: " + ", ".join(f"{n} {'fell in step ' + str(results[n]['walks'][i]['steps_completed'] + 1) if f else 'walked'}"
                                            f"{'' if not f else (' (its plan converged)' if results[n]['walks'][i]['fell_in_step_converged'] else ' (its plan did NOT converge)')}"
                                            for n, f in falls.items()))
    for param in args.by or []:
        print(falls_by_task(param, [r["tasks"][0] for r in recs], results))
    print(f"total {time.perf_counter() - t_all:.0f} s; load {os.getloadavg()}")
    if args.out:
        _write_results(args, results, [rec["tasks"][0] for rec in recs])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("compare")
    c.add_argument("--run-dir", required=True)
    c.add_argument("--walks", type=int, default=10)
    c.add_argument("--steps", type=int, default=20)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--vary", default="step_length,duration")
    c.add_argument("--repair-iterations", type=int, default=5)
    c.add_argument("--no-optimum", action="store_true")
    c.add_argument("--no-raw", action="store_true", help="leave out the raw predictions of every W^k")
    c.add_argument("--no-repair", action="store_true", help="leave out the repaired predictions")
    c.add_argument("--repair-walks", action="store_true",
                   help="plan the repaired predictions' walks as the optimum's are (simulation/walk_plan.py: a "
                        "failed repair falls back, a task change gets a transition step) instead of step by step")
    c.add_argument("--repair-controls", action="store_true",
                   help="also repair the equal-data controls' predictions (the last W^k's always are)")
    c.add_argument("--balance", default="default",
                   help="balance feedback for every model: default (as `gtl simulate`), off (joint tracking "
                        "alone) or key:value,... over BalanceGains' fields")
    c.add_argument("--lift-assist", type=float, default=None, metavar="M",
                   help="the trailing sole's early lift in the controller (default walk.DEFAULT_LIFT_ASSIST; 0: off)")
    c.add_argument("--by", action="append", metavar="PARAM",
                   help="print each model's falls against this task parameter of each walk's first task (repeatable)")
    c.add_argument("--out")
    c.add_argument("--cache", help="keep each walk's planned steps here (.npz, data only): a rerun only re-simulates")
    c.add_argument("--mcap")
    c.add_argument("--png")
    f = sub.add_parser("fixture")
    f.add_argument("--config", default="configs/talos_walk.yaml")
    f.add_argument("--out", default="tests/data/walk_centre_optimum.npz")
    b = sub.add_parser("balance")
    b.add_argument("--config", default="configs/talos_walk.yaml")
    b.add_argument("--walks", type=int, default=20)
    b.add_argument("--steps", type=int, default=20)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--vary", default="step_length,duration")
    b.add_argument("--plans", required=True, help="folder of the solved walks (one .npz per walk)")
    b.add_argument("--solve-only", action="store_true")
    b.add_argument("--repeat-first", action="store_true",
                   help="execute each walk's first plan --steps times (no task change; the same solves)")
    b.add_argument("--controller", action="append", help="NAME=off|default|key:value,... (repeatable)")
    b.add_argument("--walk-plan", choices=("periodic", "fallback", "full", "full-repeat"), default="periodic",
                   help="periodic: the tasks' periodic optima as solved, failed solves executed (the earlier "
                        "measurement); fallback: failed solves replaced (simulation/walk_plan.py); full: and "
                        "transition steps between tasks; full-repeat: and where a transition fails, the step "
                        "before repeated instead of the new orbit blended in")
    b.add_argument("--first-only", action="store_true",
                   help="solve only each walk's first task and execute it --steps times (--repeat-first without "
                        "the other steps' solves)")
    b.add_argument("--replan", choices=("off", "measured", "planned"), default="off",
                   help="re-solve each step from the measured joint state as it starts (simulation/replan.py): "
                        "measured: positions and velocities; planned: measured positions, the plan's velocities")
    b.add_argument("--velocity-blend", action="store_true",
                   help="the velocity reference of each step from the measured velocities to the plan's over the blend "
                        "window (simulation/walk.py: the plan's impact velocity jump is not MuJoCo's)")
    b.add_argument("--replan-end", choices=("orbit", "free"), default="orbit",
                   help="a replanned step ends on the planned orbit (default) or where the task's rows let it")
    b.add_argument("--lift-assist", type=float, default=None, metavar="M",
                   help="raise the trailing sole's reference by M metres early in each step (simulation/walk.py; "
                        "default walk.DEFAULT_LIFT_ASSIST, 0.01; 0: the plans' references alone, as before 2026-12-22)")
    b.add_argument("--replan-iter", type=int, default=150, help="Ipopt iteration budget of a replan")
    b.add_argument("--by", action="append", metavar="PARAM",
                   help="also print the falls against this task parameter of each walk's first task (repeatable)")
    b.add_argument("--out")
    args = ap.parse_args(argv)
    {"compare": compare, "fixture": fixture, "balance": balance}[args.cmd](args)


if __name__ == "__main__":
    main()
