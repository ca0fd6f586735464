"""Every seed's checkpoints against the stored test optima, with seed-inclusive intervals: no solves.

    .venv/bin/python benchmarks/seeds_vs_original.py --root /work/runs/walk14 --runs gtl0_N150_rho1_seed0 \
        gtl0_N150_rho1_seed1 gtl0_N150_rho1_seed2

The test originals are read from the first run's evaluation (every run of a table2 campaign has the
same test tasks); each run's W^0, W^1 (its last two iterations) and the equal-data control of its
evaluation folder predict them; printed: mean and median norm-inf error per model (mean +- standard
deviation over the runs) and the last W^k minus each other model with `metrics.seed_paired_ci`.
What `gtl report` gives once every run is evaluated, available as soon as the checkpoints are.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> None:
    from gtl_pipeline.metrics import norm_inf_error, seed_paired_ci
    from gtl_pipeline.problems.registry import get_bundle
    from gtl_pipeline.training import load_checkpoint
    from orchestrator.run import open_run
    from orchestrator.sampling import EVALUATION_ITERATION

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", required=True)
    ap.add_argument("--runs", nargs="+", required=True)
    a = ap.parse_args()
    ctxs = [open_run(Path(a.root) / r, show_progress=False, solves=False, create=False) for r in a.runs]
    ref = ctxs[0]
    orig = ref.rd.evaluation_shards("originals", "trajectories", EVALUATION_ITERATION).read_trajectories()
    orig = orig.select(np.argsort(orig.task_id))
    ok = orig.converged
    ch = get_bundle(ref.problem.name).error_indices(ref.problem)
    errors: dict[str, dict[int, np.ndarray]] = {}
    last = None
    for i, ctx in enumerate(ctxs):
        its = ctx.rd.completed_iterations()
        models = {("Regression W^0" if k == 0 else f"W^{k}"): ctx.rd.checkpoint(k) for k in its}
        last = f"W^{its[-1]}"
        for path in sorted(ctx.rd.evaluation_dir().glob("control_regression_upto_*.pt")):
            models["equal-data control"] = path
        for name, path in models.items():
            X, _ = load_checkpoint(path)[0].predict(orig.tau)
            errors.setdefault(name, {})[i] = norm_inf_error(X[ok], orig.X[ok], ch)
    print(f"{int(ok.sum())} of {len(ok)} test tasks with an optimum; {len(ctxs)} runs")
    for name, d in errors.items():
        mean, med = [d[i].mean() for i in sorted(d)], [np.median(d[i]) for i in sorted(d)]
        sd = (lambda v: np.std(v, ddof=1) if len(v) > 1 else 0.0)
        print(f"{name:<22} runs {len(d)}: mean {np.mean(mean):.4f} +- {sd(mean):.4f}, median {np.mean(med):.4f} "
              f"+- {sd(med):.4f} (per run means {', '.join(f'{m:.4f}' for m in mean)})")
    for other in errors:
        if other == last:
            continue
        runs = sorted(set(errors[last]) & set(errors[other]))
        for stat in ("mean", "median"):
            ci = seed_paired_ci([(errors[last][i], errors[other][i]) for i in runs], statistic=stat)
            print(f"{last} minus {other}, {stat}: {ci['diff']:+.4f} [{ci['low']:+.4f}, {ci['high']:+.4f}] "
                  f"(per run {', '.join(f'{v:+.4f}' for v in ci['per_run'])})")


if __name__ == "__main__":
    main()
