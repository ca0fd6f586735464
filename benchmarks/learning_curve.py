"""Learning curve of W^0 on a solved run: the metric vs gradient steps (train and validation), the
training throughput, and the baselines (kNN, polynomial ridge, per-side ridge) on the same split.

    gtl solve --config configs/swingup.yaml --tasks 1000 --out /tmp/sw1000
    python benchmarks/learning_curve.py --run /tmp/sw1000 [--set steps=30000 --set lr=0.002 ...]
        [--png docs/img/swingup_learning_curve.png] [--json /tmp/curve.json]

The training settings are the run config's `training:` section with `--set` overrides; the model is
trained on iteration 0's optima with the train() split (val_fraction, seed), exactly as `gtl iterate`
trains W^0. Everything is chosen on that validation split, never on the evaluation's test seed.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gtl_pipeline.baselines import fit_baselines  # noqa: E402
from gtl_pipeline.config import TrainConfig, parse_config  # noqa: E402
from gtl_pipeline.metrics import norm_inf_error, summarize_errors  # noqa: E402
from gtl_pipeline.training import split_indices, train  # noqa: E402
from storage import RunDir  # noqa: E402


def _value(text: str):
    return yaml.safe_load(text)


def plot_curve(path, history, best_step, stat, baselines, title, ylabel) -> None:
    """Metric vs gradient steps (train and validation), the selected step and the baselines' levels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([e["step"] for e in history])
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for key, label, style in ((f"train_metric_{stat}", f"train ({stat})", "-"),
                              (f"val_metric_{stat}", f"validation ({stat})", "-"),
                              ("val_metric_mean", "validation (mean)", "--")):
        ax.plot(steps, [e[key] for e in history], style, marker=".", ms=3, label=label)
    ax.axvline(best_step, color="grey", lw=0.8, ls=":", label=f"selected step {best_step}")
    for (name, level), color in zip(baselines, ("tab:red", "tab:purple", "k", "tab:brown")):
        ax.axhline(level, lw=0.9, ls="-.", color=color, label=f"baseline {name} (validation {stat})")
    ax.set_yscale("log")
    ax.set_xlabel("gradient step")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", required=True, help="a run directory with iteration 0 solved (gtl solve)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="training override")
    ap.add_argument("--png", default=None, help="write the learning-curve figure here")
    ap.add_argument("--json", default=None, help="write the curve and the numbers here")
    ap.add_argument("--no-baselines", action="store_true")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: the config's)")
    ap.add_argument("--plot-json", default=None, help="only draw --png from a --json file written before")
    args = ap.parse_args(argv)
    if args.plot_json:
        d = json.loads(Path(args.plot_json).read_text())
        t = d["training"]
        plot_curve(args.png, d["history"], d["summary"]["best_step"], t["select_statistic"], d.get("baseline_levels", []),
                   f"{d['problem']}: W^0 on {d['n']} optima, batch {t['batch_size']}, lr {t['lr']:g} ({t['lr_schedule']})",
                   d.get("ylabel", "norm-inf error"))
        return d

    rd = RunDir(args.run)
    cfg = parse_config(rd.config(), str(rd.root / "config.yaml"))
    problem, bundle = cfg.make_problem(), cfg.bundle
    over = dict(kv.split("=", 1) for kv in args.set)
    tc = dataclasses.replace(cfg.training, **{k: _value(v) for k, v in over.items()})
    if args.threads is not None:
        tc = dataclasses.replace(tc, num_threads=args.threads)
    tc = TrainConfig(**tc.to_dict())  # re-validated
    batch = rd.shards_of(0, "trajectories").read_trajectories()
    ok = batch.converged
    tau, X, T = batch.tau[ok], batch.X[ok], batch.T[ok]
    ch = bundle.error_indices(problem)
    load = os.getloadavg()
    print(f"{problem.name}: {len(tau)} optima, metric norm-inf on {bundle.error_channel_names(problem)} "
          f"[{bundle.metric.unit}]; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} on {os.cpu_count()} cores")
    print("training:", {k: v for k, v in tc.to_dict().items()})

    stat = tc.select_statistic
    print(f"\n{'step':>7} {'epoch':>7} {'lr':>9} {'train loss':>11} {'val loss':>10} "
          f"{'train ' + stat:>13} {'val ' + stat:>11} {'val mean':>9} {'traj/s':>7}")

    def show(e: dict) -> None:
        rate = e["steps_time_s"] and (e["step"] - show.last) * tc.batch_size / e["steps_time_s"]
        show.last = e["step"]
        print(f"{e['step']:7d} {e['epoch']:7.1f} {e['lr']:9.2e} {e['train_loss']:11.4g} {e['val_loss'] or 0:10.4g} "
              f"{e[f'train_metric_{stat}']:13.4f} {e[f'val_metric_{stat}'] or 0:11.4f} "
              f"{e['val_metric_mean'] or 0:9.4f} {rate or 0:7.0f}", flush=True)

    show.last = 0
    t0 = time.perf_counter()
    res = train(tau, X, T, tc, cfg.network, error_channels=ch, channel_weights=problem.channel_weights(),
                progress=show)
    wall = time.perf_counter() - t0
    tr_idx, va_idx = split_indices(len(tau), tc.val_fraction, tc.seed)
    rows = {}
    Xp, _ = res.net.predict(tau[va_idx])
    rows["network"] = summarize_errors(norm_inf_error(Xp, X[va_idx], ch))
    Xp_tr, _ = res.net.predict(tau[tr_idx])
    rows["network (train)"] = summarize_errors(norm_inf_error(Xp_tr, X[tr_idx], ch))
    load = os.getloadavg()
    print(f"\nselected step {res.best_step} of {res.steps_run} (by {res.selected_by}), wall {wall:.1f} s, "
          f"{res.train_samples_per_s:.0f} trajectories/s, {res.epoch_time_s:.3f} s per epoch of {res.n_train} "
          f"on {res.device}; load average now {load[0]:.2f}")
    fits, levels = [], []
    if not args.no_baselines:
        t1 = time.perf_counter()
        fits = fit_baselines(tau[tr_idx], X[tr_idx], T[tr_idx], ch, split_index=bundle.switch_index(problem),
                             seed=tc.seed, statistic=stat)
        for f in fits:
            Xb, _ = f.model.predict(tau[va_idx])
            rows[f"{f.name} {f.params}"] = summarize_errors(norm_inf_error(Xb, X[va_idx], ch))
            levels.append((f.name, rows[f"{f.name} {f.params}"][stat]))
        print(f"baselines fitted and selected in {time.perf_counter() - t1:.1f} s")
    print(f"\nvalidation split ({len(va_idx)} tasks; 'train' row: the {len(tr_idx)} training tasks):")
    for name, s in rows.items():
        print(f"  {name:<58} median {s['median']:.4f}  mean {s['mean']:.4f}  p90 {s['p90']:.4f}  max {s['max']:.3f}")

    out = {"problem": problem.name, "n": int(len(tau)), "training": tc.to_dict(), "summary": res.summary(),
           "history": res.history, "rows": rows, "baseline_levels": levels,
           "ylabel": f"norm-inf error on {', '.join(bundle.error_channel_names(problem))} [{bundle.metric.unit}]", "wall_s": wall, "load_avg": list(os.getloadavg())}
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=float))
    if args.png:
        plot_curve(args.png, res.history, res.best_step, stat, levels,
                   f"{problem.name}: W^0 on {len(tau)} optima, batch {tc.batch_size}, lr {tc.lr:g} ({tc.lr_schedule})",
                   f"norm-inf error on {', '.join(bundle.error_channel_names(problem))} [{bundle.metric.unit}]")
    return out


if __name__ == "__main__":
    main()
