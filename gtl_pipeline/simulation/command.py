"""`gtl simulate`: walks of planned steps in MuJoCo, tracked by the joint controller with balance
feedback (simulation/balance.py; --no-balance: joint tracking alone).

Where the steps come from (exactly one):
  --run-dir D [--iteration K] | --checkpoint F --config C   a planner: the network's predictions,
                                                            or with --repair their bounded repairs
  --config C alone                                          the optimum: each task solved by the
                                                            project's solver (the reference)
  --plan-file F.npz (repeatable)                            steps written by `gtl plan --out` (or
                                                            benchmarks/closed_loop.py fixture),
                                                            executed in order, cycling

Task sequences (not with --plan-file): --walks walks of --steps steps, drawn in the central 90% of
the task ranges (gtl_pipeline/simulation/tasks.py), the same for every source with the same --seed;
--vary names the parameters that change at every step, the floor is flat and level.

Output: one line per walk and a summary (or --json); --mcap writes the first walk for Foxglove,
--png a strip of frames of it. Bad input exits with status 2 and one line.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import click
import numpy as np


class SimulateError(click.ClickException):
    exit_code = 2


def _load_plan_file(path: str):
    """A PlannedStep from an .npz of `gtl plan --out` (X, T, U, tau, param_names, extra_base_v)."""
    from .walk import PlannedStep

    try:
        z = np.load(path, allow_pickle=False)
        names = [str(n) for n in z["param_names"]]
        tau = dict(zip(names, np.asarray(z["tau"], float).tolist()))
        X, T = np.asarray(z["X"], float), float(z["T"])
        if "U" not in z:
            raise SimulateError(f"--plan-file {path}: no torques U (write it with `gtl plan --run-dir ...` or "
                                "`--config`, which evaluate the torques)")
        U = np.asarray(z["U"], float)
        bv = np.asarray(z["extra_base_v"], float)[0] if "extra_base_v" in z else None
    except SimulateError:
        raise
    except (OSError, ValueError, KeyError) as exc:
        raise SimulateError(f"--plan-file {path}: not a step file ({type(exc).__name__}: {exc})") from None
    if X.ndim != 2 or X.shape[1] != 24 or U.shape != (X.shape[0], 12) or not math.isfinite(T) or T <= 0:
        raise SimulateError(f"--plan-file {path}: expected X [L, 24], U [L, 12] and T > 0, got X {list(X.shape)}, "
                            f"U {list(U.shape)}, T {T}")
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(U))):
        raise SimulateError(f"--plan-file {path}: X or U is not finite")
    return PlannedStep(tau=tau, X=X, T=T, U=U, base_v0=bv, source=Path(path).name)


MAX_LIFT_ASSIST = 0.05  # m: more lifts the trailing sole past what the plans' swing needs early on


def _fmt(v, spec=".3g") -> str:
    return "nan" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def _walk_line(i: int, m: dict) -> str:
    state = f"FELL at {_fmt(m['fall_time_s'], '.2f')} s (step {m['steps_completed'] + 1})" if m["fell"] else "walked"
    return (f"walk {i}: {state}, {m['steps_completed']}/{m['steps_planned']} steps; tracking p95 "
            f"{_fmt(m['tracking_p95_rad'])} rad (max {_fmt(m['tracking_max_rad'])}); CoP beyond the margin "
            f"{_fmt(100 * m['cop_outside_margin'], '.1f')}% of stance, at the edge {_fmt(100 * m['cop_at_edge'], '.1f')}%; "
            f"speed {_fmt(m['achieved_speed'])} / {_fmt(m['desired_speed'])} m/s (ratio {_fmt(m['speed_ratio'], '.3f')})")


@click.command("simulate")
@click.option("--run-dir", type=click.Path(file_okay=False), default=None,
              help="A run directory: plan with its latest recorded checkpoint (or --iteration's).")
@click.option("--iteration", "k", type=click.IntRange(0, None), default=None, help="With --run-dir: plan with W^k.")
@click.option("--checkpoint", type=click.Path(dir_okay=False), default=None,
              help="A checkpoint file (outside a run: with --config).")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="Alone: simulate the optimum of each task (solved). With --checkpoint: its problem.")
@click.option("--plan-file", "plan_files", multiple=True, type=click.Path(dir_okay=False),
              help="A step .npz (`gtl plan --out`); repeatable, executed in order and cycled for --steps.")
@click.option("--repair", is_flag=True, help="Execute the planner's repaired predictions.")
@click.option("--repair-iterations", type=click.IntRange(1, 100000), default=5, show_default=True)
@click.option("--walks", type=click.IntRange(1, 100000), default=1, show_default=True)
@click.option("--steps", "n_steps", type=click.IntRange(1, 1000), default=20, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True, help="Task sequences (the same for every source).")
@click.option("--vary", default="step_length,duration", show_default=True,
              help="Task parameters that change at every step (comma-separated; '' for none).")
@click.option("--mcap", "mcap_path", type=click.Path(dir_okay=False), default=None,
              help="Write the first walk as MCAP (Foxglove 3D panel).")
@click.option("--png", "png_path", type=click.Path(dir_okay=False), default=None,
              help="Write a strip of frames of the first walk.")
@click.option("--balance/--no-balance", default=True, show_default=True,
              help="Add the balance feedback (simulation/balance.py: pelvis attitude through the stance leg, "
                   "swing-foot placement on the capture point) to the joint tracker.")
@click.option("--lift-assist", type=float, default=None,
              help="Metres the trailing sole's reference is raised early in each step [default: "
                   "walk.DEFAULT_LIFT_ASSIST, 0.01; 0: the plan's references alone].")
@click.option("--json", "as_json", is_flag=True, help="Print every walk's metrics and the summary as JSON.")
def simulate(run_dir, k, checkpoint, config_path, plan_files, repair, repair_iterations, walks, n_steps, seed, vary,
             mcap_path, png_path, balance, lift_assist, as_json):
    """Closed-loop walks in MuJoCo: falls, CoP, tracking error and speed (docs/simulation.md)."""
    sources = [bool(run_dir), bool(checkpoint), bool(plan_files)]
    if sum(sources) > 1:
        raise SimulateError("give one of --run-dir, --checkpoint or --plan-file (or --config alone for the optimum)")
    if not any(sources) and not config_path:
        raise SimulateError("nothing to simulate: give --run-dir, --checkpoint (+ --config), --plan-file, "
                            "or --config alone for the optimum")
    if plan_files and (config_path or repair):
        raise SimulateError("--plan-file: the steps are already planned (no --config, no --repair)")
    if repair and not (run_dir or checkpoint):
        raise SimulateError("--repair: repairs a planner's predictions (give --run-dir or --checkpoint)")
    if k is not None and not run_dir:
        raise SimulateError("--iteration: only with --run-dir")
    for p in plan_files:
        if not Path(p).is_file():
            raise SimulateError(f"--plan-file {p}: no such file")
    for flag, p in (("--run-dir", run_dir), ("--checkpoint", checkpoint), ("--config", config_path)):
        if p and not Path(p).exists():
            raise SimulateError(f"{flag} {p}: no such {'directory' if flag == '--run-dir' else 'file'}")
    vary_names = [v.strip() for v in vary.split(",") if v.strip()]

    from .balance import BalanceGains
    from .runner import run_walk, walk_sequences
    from .walk import DEFAULT_LIFT_ASSIST

    lift = DEFAULT_LIFT_ASSIST if lift_assist is None else float(lift_assist)
    if not (0.0 <= lift <= MAX_LIFT_ASSIST):  # NaN too
        raise SimulateError(f"--lift-assist {lift_assist}: metres in [0, {MAX_LIFT_ASSIST}]")

    rows, first = [], None
    if plan_files:
        planned = [_load_plan_file(p) for p in plan_files]
        sequences = [[planned[i % len(planned)] for i in range(n_steps)] for _ in range(walks)]
        source_name = "plan-file " + ", ".join(Path(p).name for p in plan_files)

        def source_for(seq):
            it = iter(seq)
            return [s.tau for s in seq], (lambda task: next(it))
    else:
        source, task_space, source_name = _make_source(run_dir, k, checkpoint, config_path, repair, repair_iterations)
        try:
            sequences = walk_sequences(task_space, walks, n_steps, seed, vary=vary_names)
        except ValueError as exc:
            raise SimulateError(f"--vary: {exc}") from None

        def source_for(seq):
            return seq, source
    cache: dict = {}
    for i, seq in enumerate(sequences):
        tasks, src = source_for(seq)
        try:
            log, m, sim = run_walk(tasks, src, sim_cache=cache, balance=BalanceGains() if balance else None,
                                   lift_assist=lift)
        except Exception as exc:
            from gtl_pipeline.planner import PlannerError

            if isinstance(exc, PlannerError):
                raise SimulateError(str(exc).splitlines()[0]) from None
            raise
        m["walk"], m["source"] = i, source_name
        rows.append(m)
        if first is None:
            first = (log, sim, m)
        if not as_json:
            click.echo(_walk_line(i, m))
    from .metrics import summarise

    controller = ("joint PD + balance" if balance else "joint PD") + (f" + {1000 * lift:g} mm lift-off assist" if lift else "")
    summary = summarise(rows) | {"source": source_name, "controller": controller, "lift_assist_m": lift}
    written = {}
    if first is not None and mcap_path:
        from .recording import write_walk

        written["mcap"] = str(write_walk(mcap_path, first[0], first[1], first[2]))
    if first is not None and png_path:
        from .render import write_strip

        path, used = write_strip(png_path, first[1], first[0], title=f"{source_name}, walk 0")
        written["png"], written["png_renderer"] = str(path), used
    if as_json:
        click.echo(json.dumps({"walks": rows, "summary": summary, "written": written}, indent=1,
                              default=lambda o: None if isinstance(o, float) and not math.isfinite(o) else str(o)))
        return
    lo, hi = summary["no_fall_interval_95"]
    click.echo(f"{source_name}, {summary['controller']}: {summary['no_fall']}/{summary['walks']} walks without a fall "
               f"(95% interval {lo:.2f}-{hi:.2f}); tracking p95 median "
               f"{_fmt(summary['tracking_p95_rad_median'])} rad; speed ratio median {_fmt(summary['speed_ratio_median'], '.3f')}")
    for key, p in written.items():
        if key != "png_renderer":
            click.echo(f"wrote {p}")


def _make_source(run_dir, k, checkpoint, config_path, repair, repair_iterations):
    """(source, task space, name) of the flags."""
    from gtl_pipeline.config import ConfigError

    from .sources import OptimumSource, PlannerSource

    try:
        if run_dir or checkpoint:
            from gtl_pipeline.planner import Planner, PlannerError

            try:
                planner = Planner.load(run_dir or checkpoint, iteration=k, problem_config=config_path, torch_threads=1)
            except PlannerError as exc:
                raise SimulateError(str(exc).splitlines()[0]) from None
            if planner.problem is None:
                raise SimulateError(f"{checkpoint}: a lone checkpoint needs --config (its problem gives the torques)")
            src = PlannerSource(planner, repair=repair, repair_iterations=repair_iterations)
            return src, planner.problem.task_space, src.name + f" (iteration {planner.iteration})"
        from gtl_pipeline.config import load_config

        cfg = load_config(config_path)
        problem = cfg.make_problem()
        return OptimumSource(problem), problem.task_space, "optimum"
    except ConfigError as exc:
        raise SimulateError(str(exc).splitlines()[0]) from None
    except Exception as exc:
        from storage import StorageError

        if isinstance(exc, (StorageError, FileNotFoundError)):
            raise SimulateError(str(exc).splitlines()[0]) from None
        raise
