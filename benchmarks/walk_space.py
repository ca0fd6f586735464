"""The walking problem over its whole declared task space: feasible fraction, success, best-of-k (issue 16).

    .venv/bin/python benchmarks/walk_space.py [--config configs/talos_walk.yaml] [--n 150] [--k 3]
        [--seed 0] [--workers 1] [--out /tmp/walk_space] [--set key=value ...] [--summary-only]
        [--resume] [--continuation 6] [--only-rejected EARLIER/tasks.jsonl]

Samples ``--n`` tasks uniformly over the config's task space (`TaskSpace.sample`, the pipeline's
sampler) and solves each with the multi-start policy (problems/multistart.py, ``--k`` starts: the
half-sitting guess, the IK guess, the nearest task this process solved before), keeping the best.
The kept optimum is re-checked by the Pinocchio validator (the config's tolerances). Per task one
JSON line in ``<out>/tasks.jsonl`` (written as it goes: an interrupted run keeps what it did;
``--resume`` appends the tasks of the same sample that are not there yet, so a run grows towards
``--n`` in pieces), then ``<out>/summary.json``:

* outcomes: converged (some start converged) / infeasible (every start Infeasible_Problem_Detected)
  / failed (the rest); feasible fraction = converged / n (infeasible tasks are the declared space's
  part where the step cannot be done, as far as k starts of Ipopt can tell);
* success = converged and validated, over the tasks that are not infeasible;
* single-start miss: among tasks with >= 2 converged starts, how often the first start's cost (or a
  failure of the first start) misses the best by > 1 %; the number of distinct optima per task;
* cost split of the kept optima (median share of J per term) and the landing: normal sole speed
  before impact vs the task's touchdown_speed bound (how often the bound is active).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import yaml

_S: dict = {}


def _init(section, k=None, continuation=None):
    """The config's multi-start policy (problem.multistart, elastic verdict included), --k and
    --continuation overriding it where given."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from gtl_pipeline.problems import multistart as ms
    from gtl_pipeline.problems.registry import make_problem
    from gtl_pipeline.problems.talos_walk.validator import VALIDATOR

    pb = make_problem(section)
    spec = dict(ms.parse(section.get("multistart")) or ms.DEFAULTS)
    spec.update({key: v for key, v in (("k", k), ("continuation", continuation)) if v is not None})
    _S.update(pb=pb, solver=pb.build(), tol=VALIDATOR.tolerances(section), spec=spec, solved=[], validator=VALIDATOR)


def _job(args):
    from gtl_pipeline.problems import multistart as ms
    from gtl_pipeline.problems.talos_walk.problem import cost_split

    i, tau = args
    pb, solver = _S["pb"], _S["solver"]
    tau = np.asarray(tau, float)
    t0 = time.process_time()
    res, m = ms.solve_multistart(solver, tau, _S["spec"], neighbours=_S["solved"])
    row = {"i": i, "tau": tau.tolist(), "outcome": res.outcome, "starts": m.starts, "costs": m.costs,
           "statuses": m.statuses, "distinct": m.distinct, "best": m.best, "cpu": time.process_time() - t0,
           "iterations": res.iterations, "reach": m.reach, "start_iterations": m.iterations}
    if m.elastic is not None:  # the elastic verdict (problems/elastic.py): least scaled violation, its group
        from gtl_pipeline.problems import elastic

        row.update(violation=m.violation, violation_group=(elastic.group_names(solver)[m.violation_group]
                                                           if m.violation_group >= 0 else None),
                   elastic_decides=m.elastic_decides)
    if res.outcome in ("solved", "acceptable"):
        _S["solved"].append((tau, res.X, res.T))
        t = dict(zip(pb.task_space.names, tau))
        rep = _S["validator"].check(t, res.X, res.T, res.U, res.extras, tol=_S["tol"])
        row.update(valid=bool(rep.passed), failed_checks=list(rep.failed_checks), cost=res.cost,
                   violations={c: [rep.violations[c], rep.limits[c]] for c in rep.failed_checks},
                   split=cost_split(res.extras["cost_terms"]))
        # the landing sole's normal velocity before impact (the knot function's swing sole velocity, LOCAL)
        V = pb.split_numeric(res.w)
        import casadi as ca
        tq = pb.task_quantities(tau)
        N = pb.N
        out = pb._functions()["knot"](V["q"][:, N], V["v"][:, N], V["a"][:, N], V["vb"][:, N], V["ab"][:, N],
                                      V["f"][:, N] * 100.0, ca.DM(tq["morph"]), ca.DM(tq["gravity"]))
        row["landing_vz"] = float(np.asarray(out[8])[2, 0])
        row["touchdown_bound"] = float(t.get("touchdown_speed", math.nan))
    return row


def summarize(rows: list[dict]) -> dict:
    n = len(rows)
    conv = [r for r in rows if r["outcome"] in ("solved", "acceptable")]
    inf = [r for r in rows if r["outcome"] == "infeasible"]
    failed = [r for r in rows if r["outcome"] == "failed"]
    valid = [r for r in conv if r.get("valid")]
    multi = [r for r in rows if sum(math.isfinite(c) for c in r["costs"]) >= 2]

    def miss(r, j=0):
        b = min(c for c in r["costs"] if math.isfinite(c))
        c = r["costs"][j]
        return (not math.isfinite(c)) or (c - b) / abs(b) > 0.01

    conv1 = [r for r in rows if any(math.isfinite(c) for c in r["costs"])]
    split = {}
    if conv:
        for k in conv[0]["split"]:
            if k != "total":
                split[k] = float(np.median([r["split"][k] / r["split"]["total"] for r in conv]))
    land = [r for r in conv if "landing_vz" in r]
    active = [r for r in land if abs(r["landing_vz"] + r["touchdown_bound"]) < 1e-4]
    from collections import Counter
    return {
        "n": n, "converged": len(conv), "infeasible": len(inf), "failed": len(failed),
        "feasible_fraction": len(conv) / n if n else None,
        "validated": len(valid), "success_over_not_infeasible": len(valid) / (n - len(inf)) if n > len(inf) else None,
        "failed_checks": dict(Counter(c for r in conv for c in r.get("failed_checks", []))),
        "failed_statuses": dict(Counter(s for r in failed for s in r["statuses"])),
        # failed tasks where some (not all) starts ended Infeasible_Problem_Detected: not called infeasible
        "failed_with_some_infeasible_starts": sum("Infeasible_Problem_Detected" in r["statuses"] for r in failed),
        "first_start_converged": sum(math.isfinite(r["costs"][0]) for r in rows),
        "any_start_converged_first_did_not": sum(not math.isfinite(r["costs"][0]) for r in conv1),
        "first_start_statuses": dict(Counter(r["statuses"][0] for r in rows)),
        "tasks_with_2plus_converged_starts": len(multi),
        "first_start_misses_best_by_1pct": sum(miss(r) for r in conv1),
        "first_start_miss_fraction": sum(miss(r) for r in conv1) / len(conv1) if conv1 else None,
        "first_start_miss_fraction_among_multi": sum(miss(r) for r in multi) / len(multi) if multi else None,
        "distinct_optima_histogram": dict(Counter(len(r["distinct"]) for r in conv)),
        "best_start_kind": dict(Counter(r["starts"][r["best"]] for r in conv)),
        "median_cost_share": split,
        "impact_share_max": max((r["split"]["impact_loss"] / r["split"]["total"] for r in conv), default=None),
        "touchdown_bound_active": f"{len(active)}/{len(land)}",
        "median_cpu_s_per_task": float(np.median([r["cpu"] for r in rows])) if rows else None,
        "p90_cpu_s_per_task": float(np.percentile([r["cpu"] for r in rows], 90)) if rows else None,
        "continuation_ran": sum(math.isfinite(r.get("reach", math.nan)) for r in rows),
        "continuation_reached_task": sum(r.get("reach") == 1.0 for r in rows),
        "success_wilson95": _wilson(len(valid), n - len(inf)),
        "feasible_wilson95": _wilson(len(conv), n),
        # the statuses of the non-converged tasks: every start (continuation attempts at the task
        # included) infeasible is the policy's verdict; 'no start converged and every start that ended
        # with a verdict (not at the iteration limit) says infeasible, at least two' is a looser reading
        "failed_all_verdicts_infeasible": sum(
            sum(s == "Infeasible_Problem_Detected" for s in r["statuses"]) >= 2
            and all(s in ("Infeasible_Problem_Detected", "Maximum_Iterations_Exceeded") for s in r["statuses"])
            for r in failed),
        "failed_reach": sorted(round(r.get("reach", math.nan), 3) for r in failed),
        # the elastic verdict (config problem.multistart.elastic): where it ran, its minimum violations
        "elastic_ran": sum("violation" in r for r in rows),
        "elastic_infeasible_violation_min_max": ([min(r["violation"] for r in inf if "violation" in r),
                                                  max(r["violation"] for r in inf if "violation" in r)]
                                                 if any("violation" in r for r in inf) else None),
        "elastic_groups": dict(Counter(r["violation_group"] for r in rows if r.get("violation_group"))),
        "where_not_success": _where(rows),
    }


def _where(rows: list[dict]) -> dict:
    """Tasks that are not a success (failed, infeasible, or converged and rejected) by duration x
    pelvis_sway bin (the corner of issue 16): 'bin': [not success, tasks]."""
    from gtl_pipeline.problems.talos_walk.problem import GAIT16_TASK_SPACE

    names = list(GAIT16_TASK_SPACE)
    if not rows or len(rows[0]["tau"]) != len(names):
        return {}
    pd, ps = names.index("duration"), names.index("pelvis_sway")
    out: dict = {}
    for r in rows:
        d, w = r["tau"][pd], r["tau"][ps]
        key = f"duration {'<0.7' if d < 0.7 else '0.7-1.0' if d < 1.0 else '>=1.0'}, sway {'<0.1' if w < 0.1 else '>=0.1'}"
        bad = not (r["outcome"] in ("solved", "acceptable") and r.get("valid"))
        v = out.setdefault(key, [0, 0])
        v[0] += int(bad)
        v[1] += 1
    return dict(sorted(out.items()))


def _wilson(k: int, n: int, z: float = 1.96):
    """95 % Wilson score interval of a proportion k / n."""
    if n == 0:
        return None
    p = k / n
    c = (p + z * z / (2 * n)) / (1 + z * z / n)
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [c - h, c + h]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default=os.path.join(os.path.dirname(__file__), "..", "configs", "talos_walk.yaml"))
    ap.add_argument("--n", type=int, default=150)
    ap.add_argument("--k", type=int, default=None, help="starts per task (default: the config's problem.multistart)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", default="/tmp/walk_space")
    ap.add_argument("--set", nargs="*", default=[], help="problem.key=value (YAML value)")
    ap.add_argument("--summary-only", action="store_true")
    ap.add_argument("--resume", action="store_true", help="append the sample's tasks not yet in tasks.jsonl")
    ap.add_argument("--continuation", type=int, default=None,
                    help="solves of the continuation where no start converged (0: off; default: the config's)")
    ap.add_argument("--only-rejected", default=None, metavar="TASKS_JSONL",
                    help="solve only the tasks of the sample that converged but failed the validator in that "
                         "earlier run's tasks.jsonl (the same --n and --seed): an A/B of a change on them")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    path = os.path.join(a.out, "tasks.jsonl")
    if not a.summary_only:
        section = yaml.safe_load(open(a.config))["problem"]
        for kv in a.set:
            key, val = kv.split("=", 1)
            section[key] = yaml.safe_load(val)
        from gtl_pipeline.problems.registry import make_problem
        taus = make_problem(section).task_space.sample(a.n, a.seed)
        done = {json.loads(x)["i"] for x in open(path)} if a.resume and os.path.exists(path) else set()
        jobs = [(i, t) for i, t in enumerate(taus.tolist()) if i not in done]
        if a.only_rejected:
            earlier = [json.loads(x) for x in open(a.only_rejected)]
            keep = {r["i"] for r in earlier if r["outcome"] in ("solved", "acceptable") and not r.get("valid", True)}
            same = all(r["i"] < len(taus) and np.allclose(r["tau"], taus[r["i"]]) for r in earlier if r["i"] in keep)
            if not same:
                print(f"--only-rejected: {a.only_rejected} is not this sample (--n {a.n} --seed {a.seed})", file=sys.stderr)
                raise SystemExit(2)
            jobs = [(i, t) for i, t in jobs if i in keep]
        with open(path, "a" if a.resume else "w") as f, \
                ProcessPoolExecutor(a.workers, initializer=_init, initargs=(section, a.k, a.continuation)) as ex:
            for row in ex.map(_job, jobs):
                f.write(json.dumps(row) + "\n")
                f.flush()
    rows = [json.loads(x) for x in open(path)]
    s = summarize(rows)
    json.dump(s, open(os.path.join(a.out, "summary.json"), "w"), indent=1)
    print(json.dumps(s, indent=1))


if __name__ == "__main__":
    main()
