"""Learning experiments with their controls, resumable (every run is an ordinary run directory).

    python benchmarks/experiments.py table2 --config configs/swingup.yaml --root /work/runs/sw --n 1000 \
        --iterations 3 --seeds 0 1 2
    python benchmarks/experiments.py rho-sweep --config configs/swingup.yaml --root /work/runs/sw --n 1000 \
        --rhos 0.3 1 3 10 30
    python benchmarks/experiments.py learning-curve --config configs/swingup.yaml --root /work/runs/sw \
        --ns 500 1000 2000 5000

- table2: Regression, GTL-0 and full GTL on the same solve budget (N per iteration, `--iterations`
  iterations; GTL-0 solves fresh tasks, GTL re-solves a fixed set), each with several seeds (gtl.seed
  and training.seed), evaluated on the held-out test split with the equal-data Regression control,
  then `gtl report` over the seeds. Prints the Table II analogue of each method.
- rho-sweep: GTL-0 at each rho, evaluated on the VALIDATION split (settings are chosen there, never on
  the test tasks); prints rho * D / (J/J0), the guided/original cost ratio and the errors.
- learning-curve: Regression and GTL-0 (2 iterations) at several N, test split.
- regression-curve: Regression at nested N from the optima a table2 GTL-0 run already holds
  (iteration 0 + its control's originals): no new solves, the same epochs at every N (steps
  proportional to N), several training seeds, scored against the test originals.
- training-seeds: the networks of finished runs retrained with other training seeds on the same
  solves (no new solves), scored against the test originals: the spread that the training seed alone makes.

A run folder that already holds finished iterations resumes where it stopped; interrupt freely.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


OVERRIDES: dict[str, dict] = {}  # --set section.key=value, applied to every run


def _config(base: dict, root: Path, name: str, **sections) -> Path:
    cfg = json.loads(json.dumps(base))
    for section, values in [*OVERRIDES.items(), *sections.items()]:
        cfg.setdefault(section, {}).update(values)
    path = root / "configs" / f"{name}.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    text = yaml.safe_dump(cfg, sort_keys=False)
    if not path.exists() or path.read_text() != text:
        path.write_text(text)
    return path


def _run(root: Path, name: str, cfg_path: Path, iterations: int, split: str = "test", control: bool = True,
         originals_from: Path | None = None) -> dict:
    from orchestrator.evaluation import evaluate_run
    from orchestrator.iteration import run
    from storage import RunDir

    run_dir = root / name
    done = RunDir(run_dir).completed_iterations() if RunDir(run_dir).exists() else []
    t0 = time.perf_counter()
    if len(done) < iterations:
        run(run_dir, cfg_path if not done else None, iterations - len(done), show_progress=False)
    res = evaluate_run(run_dir, control=control, show_progress=False, split=split, originals_from=originals_from)
    print(f"  {name}: {len(done)} -> {iterations} iterations, {time.perf_counter() - t0:.0f} s", flush=True)
    return res


def _rows(res: dict, vs: str) -> dict:
    return {r["model"]: r for r in res["rows"] if r["vs"] == vs}


def table2(a, base):
    from orchestrator.report import write_report

    root = Path(a.root)
    for method, extra in (("gtl0", {}), ("gtl", {"alpha": a.alpha})):
        if method not in a.methods:
            continue
        names = []
        for seed in a.seeds:
            name = f"{method}_N{a.n}_rho{a.rho:g}_seed{seed}"
            cfg = _config(base, root, name, gtl={"method": method, "n_tasks": a.n, "rho": a.rho, "seed": seed,
                                                 "max_iterations": a.iterations, **extra},
                          training={"seed": seed})
            # Every run has the same problem and test split: the test tasks' optima are solved once,
            # by the first run evaluated, and copied by the others (adopt_originals checks the tasks).
            first = next((root / f"gtl0_N{a.n}_rho{a.rho:g}_seed{s}" for s in a.seeds
                          if (root / f"gtl0_N{a.n}_rho{a.rho:g}_seed{s}" / "evaluation").is_dir()), None)
            _run(root, name, cfg, a.iterations, control=method in a.control_for,
                 originals_from=first if first is not None and first.name != name else None)
            names.append(root / name)
        md = write_report(names, root / f"report_{method}_N{a.n}", n_sweep=a.sweep, show_progress=False)
        print(f"{method}: {md}")
        print(md.read_text().split("## Table II analogue", 1)[1].split("## Figures", 1)[0])


def rho_sweep(a, base):
    root = Path(a.root)
    print("rho | median rho*D/(J/J0) | guided cost / optimal | W^1 vs guided: median | vs original: median | "
          "> 0.01 (guided)")
    for rho in a.rhos:
        name = f"gtl0_N{a.n}_rho{rho:g}_seed{a.seeds[0]}"
        cfg = _config(base, root, name, gtl={"method": "gtl0", "n_tasks": a.n, "rho": rho, "seed": a.seeds[0],
                                             "max_iterations": 2}, training={"seed": a.seeds[0]})
        res = _run(root, name, cfg, 2, split="validation", control=False)
        from storage import RunDir

        guidance = RunDir(root / name).load()["iterations"]["1"].get("guidance", {})
        g, o = _rows(res, "guided")["gtl0_iter1"], _rows(res, "original")["gtl0_iter1"]
        print(f"{rho:g} | {guidance.get('median_rho_D_over_J', float('nan')):.3g} | "
              f"{g.get('guided_cost_over_optimal_median', float('nan')):.4g} | {g['median']:.4g} | {o['median']:.4g} | "
              f"{100 * g.get('frac_above_0.01', float('nan')):.1f}%", flush=True)


def learning_curve(a, base):
    root = Path(a.root)
    print("N | Regression W^0 vs original: median / mean | GTL-0 W^1 vs guided: median / mean | control vs guided")
    for n in a.ns:
        name = f"gtl0_N{n}_rho{a.rho:g}_seed{a.seeds[0]}"
        cfg = _config(base, root, name, gtl={"method": "gtl0", "n_tasks": n, "rho": a.rho, "seed": a.seeds[0],
                                             "max_iterations": 2}, training={"seed": a.seeds[0]})
        res = _run(root, name, cfg, 2)
        o, g = _rows(res, "original"), _rows(res, "guided")
        ctrl = next((m for m in g if m.startswith("regression_control")), None)
        print(f"{n} | {o['regression']['median']:.4g} / {o['regression']['mean']:.4g} | "
              f"{g['gtl0_iter1']['median']:.4g} / {g['gtl0_iter1']['mean']:.4g} | "
              f"{g[ctrl]['median']:.4g} / {g[ctrl]['mean']:.4g}" if ctrl else "", flush=True)


def _test_originals(ctx):
    """The run's test original optima (sorted by task id), which of them solved, the metric's channels."""
    import numpy as np

    from orchestrator.evaluation import EV

    orig = ctx.rd.evaluation_shards("originals", "trajectories", EV).read_trajectories()
    orig = orig.select(np.argsort(orig.task_id))
    return orig, orig.converged, ctx.bundle.error_indices(ctx.problem)


def _score(net_path, orig, ok, ch) -> dict:
    """Norm-inf error summary of a checkpoint's predictions against the test originals."""
    from gtl_pipeline.metrics import norm_inf_error, summarize_errors
    from gtl_pipeline.training import load_checkpoint

    Z_X, _ = load_checkpoint(net_path)[0].predict(orig.tau)
    return summarize_errors(norm_inf_error(Z_X, orig.X, ch)[ok], (0.01, 0.015))


def _scores_line(s: dict) -> str:
    return (f"{s['mean']:.3g} | {s['median']:.3g} | {s['p95']:.3g} | "
            f"{100 * s['frac_above_0.01']:.1f}% | {100 * s['frac_above_0.015']:.1f}%")


def regression_curve(a, base):
    import numpy as np

    from orchestrator.evaluation import EV
    from orchestrator.run import open_run
    from orchestrator.train import fit_network, fit_targets

    run_dir = Path(a.root) / f"gtl0_N{a.n}_rho{a.rho:g}_seed{a.seeds[0]}"
    ctx = open_run(run_dir, show_progress=False)
    rd, cfg = ctx.rd, ctx.cfg
    parts = [rd.shards_of(0, "trajectories").read_trajectories()]
    for k in range(1, a.iterations):
        folder = rd.evaluation_shards(f"control_originals_iter_{k:03d}", "trajectories", EV)
        if folder.recorded():
            parts.append(folder.read_trajectories())
    tau, X, T, _ = fit_targets(parts)  # in iteration order: the first N are nested
    orig, ok, ch = _test_originals(ctx)
    out_dir = Path(a.root) / "regression_curve"
    out_dir.mkdir(exist_ok=True)
    rows = []
    print(f"{run_dir.name}: {len(tau)} original optima; test tasks {int(ok.sum())}")
    print("N | seed | steps | mean | median | p95 | > 0.01 | > 0.015", flush=True)
    for n in a.ns:
        if n > len(tau):
            print(f"{n}: only {len(tau)} optima, skipped")
            continue
        steps = int(round(cfg.training.steps * n / a.n))
        for seed in a.seeds:
            path = out_dir / f"N{n}_seed{seed}.pt"
            if not path.exists():
                import dataclasses

                training = dataclasses.replace(cfg.training, steps=steps, seed=seed)
                fit_network(ctx, tau[:n], X[:n], T[:n], path, {"n_tasks": n, "steps": steps, "seed": seed},
                            training=training, threads=a.threads)
            s = _score(path, orig, ok, ch)
            rows.append({"n": n, "seed": seed, "steps": steps, **s})
            print(f"{n} | {seed} | {steps} | {_scores_line(s)}", flush=True)
    (out_dir / "results.json").write_text(json.dumps(rows, indent=1))
    ns = sorted({r["n"] for r in rows})
    if len(ns) >= 2:  # the trend: mean error ~ c N^b over the measured N (a fit, not a promise beyond them)
        mean_at = [np.mean([r["mean"] for r in rows if r["n"] == n]) for n in ns]
        b, logc = np.polyfit(np.log(ns), np.log(mean_at), 1)
        print(f"trend over N = {ns}: mean error ~ N^{b:.2f}", flush=True)
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(5, 3.5))
        for key, marker in (("mean", "o"), ("median", "s")):
            ax.plot([r["n"] for r in rows], [r[key] for r in rows], marker, alpha=0.6, label=f"{key} (each seed)")
        ax.plot(ns, np.exp(logc) * np.asarray(ns, float) ** b, "k--", lw=1, label=f"mean ~ N^{b:.2f}")
        ax.axhline(0.01, color="grey", lw=0.8, ls=":", label="0.01 rad")
        ax.set(xscale="log", yscale="log", xlabel="original optima N", ylabel="test error vs original [rad]",
               title="Regression: error against data")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out_dir / "regression_curve.png", dpi=120)


def training_seeds(a, base):
    """The spread over training seeds on one run's data, without new solves: every trained W^k of the
    run retrained with each other training seed (chained from that seed's W^{k-1}, as the run chains
    them), scored against the test originals (each seed's own guided solves would cost a solve set)."""
    import dataclasses

    import numpy as np
    import torch

    from gtl_pipeline.training import load_checkpoint
    from orchestrator.evaluation import EV
    from orchestrator.run import open_run
    from orchestrator.solve import load_trajectories
    from orchestrator.train import fit_network, fit_targets

    torch.set_num_threads(a.threads)
    out = {}
    print("run | model | training seed | mean | median | p95 | > 0.01 | > 0.015 (vs original)", flush=True)
    for method_name in a.methods:
        run_dir = Path(a.root) / f"{method_name}_N{a.n}_rho{a.rho:g}_seed{a.seeds[0]}"
        ctx = open_run(run_dir, show_progress=False)
        method = ctx.method
        if not ctx.rd.evaluation_shards("originals", "trajectories", EV).recorded():
            print(f"{run_dir.name}: no test originals (evaluate it first)")
            continue
        orig, ok, ch = _test_originals(ctx)
        out_dir = Path(a.root) / "training_seeds" / run_dir.name
        out_dir.mkdir(parents=True, exist_ok=True)
        rows = []
        for k in ctx.rd.completed_iterations():
            tau, X, T, _ = fit_targets([load_trajectories(ctx, j) for j in method.training_iterations(k)],
                                       ctx.cfg.gtl.gamma)
            for seed in [ctx.cfg.training.seed, *[s for s in a.train_seeds if s != ctx.cfg.training.seed]]:
                if seed == ctx.cfg.training.seed:
                    path = ctx.rd.checkpoint(k)  # the run's own network
                else:
                    path = out_dir / f"W{k}_seed{seed}.pt"
                    if not path.exists():
                        init = method.init_from(k)
                        state = None if init is None else load_checkpoint(out_dir / f"W{init}_seed{seed}.pt")[0].state_dict()
                        fit_network(ctx, tau, X, T, path, {"iteration": k, "seed": seed, "n_tasks": len(tau)},
                                    training=dataclasses.replace(ctx.cfg.training, seed=seed), init_state=state,
                                    threads=a.threads)
                s = _score(path, orig, ok, ch)
                rows.append({"iteration": k, "seed": seed, **s})
                print(f"{run_dir.name} | W^{k} | {seed} | {_scores_line(s)}", flush=True)
        for k in sorted({r["iteration"] for r in rows}):
            for key in ("mean", "median", "frac_above_0.01"):
                v = [r[key] for r in rows if r["iteration"] == k]
                print(f"{run_dir.name} W^{k} {key}: {np.mean(v):.4g} ± {np.std(v):.2g} over {len(v)} seeds")
        out[run_dir.name] = rows
    (Path(a.root) / "training_seeds" / "results.json").write_text(json.dumps(out, indent=1))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("experiment", choices=["table2", "rho-sweep", "learning-curve", "regression-curve",
                                           "training-seeds"])
    ap.add_argument("--config", default="configs/swingup.yaml")
    ap.add_argument("--root", required=True, help="folder of the runs (outside the repository)")
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--ns", type=int, nargs="+", default=[500, 1000, 2000, 5000])
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--rho", type=float, default=1.0)
    ap.add_argument("--rhos", type=float, nargs="+", default=[0.3, 1, 3, 10, 30])
    ap.add_argument("--alpha", type=float, default=1.0)
    ap.add_argument("--sweep", type=int, default=101)
    ap.add_argument("--threads", type=int, default=2, help="regression-curve, training-seeds: torch threads")
    ap.add_argument("--methods", nargs="+", default=["gtl0", "gtl"], choices=["gtl0", "gtl"],
                    help="table2: the methods run; training-seeds: the runs (of --n, --rho, first --seeds) to retrain")
    ap.add_argument("--train-seeds", type=int, nargs="+", default=[0, 1, 2], help="training-seeds: training seeds")
    ap.add_argument("--control-for", nargs="+", default=["gtl0", "gtl"], choices=["gtl0", "gtl"],
                    help="table2: methods whose runs train and evaluate the equal-data Regression control "
                         "(with the same N, seed and iterations the control is the same for both)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a config value in every run (YAML value), e.g. --set training.steps=10000")
    a = ap.parse_args()
    for item in a.set:
        key, _, value = item.partition("=")
        section, _, field = key.partition(".")
        OVERRIDES.setdefault(section, {})[field] = yaml.safe_load(value)
    base = yaml.safe_load(open(a.config))
    {"table2": table2, "rho-sweep": rho_sweep, "learning-curve": learning_curve,
     "regression-curve": regression_curve, "training-seeds": training_seeds}[a.experiment](a, base)


if __name__ == "__main__":
    main()
