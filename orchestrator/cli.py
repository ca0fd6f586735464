"""The `gtl` command line: every stage of the pipeline, locally or as a cluster job.

It sits on the top floor (orchestrator/, which may import everything below it: gtl_pipeline,
workers, storage). Every command that works on a run opens it once (orchestrator.run.locked_run:
one parse of the config, one problem, one backend check) and hands that Run to the stages.

Errors a user can fix (bad config, corrupt shard, missing run) exit with status 2 and one line
naming the field or file; nothing is written before the config has been validated.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import click
import numpy as np

from gtl_pipeline.config import ConfigError


MAX_LINE = 600  # characters of an error line (a message naming many shards is cut, not wrapped)


class UserError(click.ClickException):
    exit_code = 2


def _user_error_types() -> tuple[type, ...]:
    """Exceptions a user can act on. The dispatcher's type is looked up only when its module was
    imported (if it was not, nothing of that kind can have been raised), so `gtl inspect` stays light."""
    from orchestrator.errors import StageError
    from storage import StorageError

    types = [ConfigError, StorageError, FileNotFoundError, StageError]
    for module, name in (("orchestrator.dispatch", "DispatchError"),):
        mod = sys.modules.get(module)
        if mod is not None and hasattr(mod, name):
            types.append(getattr(mod, name))
    return tuple(types)


def _one_line(exc: BaseException) -> str:
    """The message on one line (a DispatchError lists one failed shard per line)."""
    text = ""
    for line in (line.strip() for line in str(exc).splitlines()):
        if line:
            text += ("" if not text else " " if text.endswith(":") else "; ") + line
    text = text or type(exc).__name__
    return text if len(text) <= MAX_LINE else text[:MAX_LINE - 3] + "..."


def _fail_cleanly(fn):
    """Turn the errors a user can act on into one clear line instead of a traceback."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except click.ClickException:
            raise
        except Exception as exc:
            if isinstance(exc, _user_error_types()):
                raise UserError(_one_line(exc)) from None
            raise

    return wrapper


def _locked_run(run_dir, config_path=None, **kwargs):
    """orchestrator.run.locked_run: the Run of this command, under the run's lock (a second command
    on the same run refuses with one line)."""
    from orchestrator.run import locked_run

    return locked_run(run_dir, config_path, **kwargs)


def _echo_json(obj) -> None:
    click.echo(json.dumps(obj, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


@click.group()
def main():
    """Guided Trajectory Learning: learn a trajectory generator from trajectory optimisation."""


config_opt = click.option("--config", "config_path", type=click.Path(dir_okay=False),
                          help="YAML config (default: the default problem's configs/<name>.yaml).")


def execution_opts(fn):
    """--executor / --scheduler / --workers / --shard-timeout: where this invocation runs (the run's
    config is unchanged)."""
    fn = click.option("--shard-timeout", "shard_timeout", type=click.FloatRange(0, 1e9), default=None,
                      metavar="SECONDS", help="execution.shard_timeout_s for this invocation (0 = none): a "
                                              "stored limit that is too small is changed here.")(fn)
    fn = click.option("--workers", type=click.IntRange(0, None), default=None,
                      help="Workers for this invocation (overrides execution.workers; 0 = one per core).")(fn)
    fn = click.option("--scheduler", default=None, metavar="ADDRESS",
                      help="Dask scheduler address, e.g. tcp://host:8786 (implies --executor dask).")(fn)
    fn = click.option("--executor", default=None,
                      help="Executor backend for this invocation: local, dask, slurm, serial (overrides "
                           "execution.executor; where a run executes does not change the run).")(fn)
    return fn


def _execution_overrides(executor, scheduler, workers, shard_timeout=None) -> dict | None:
    """The execution overrides of the flags (checked with the run's config when the Run opens: one
    line naming the field, before anything is written). No config is read here."""
    over: dict = {}
    if shard_timeout is not None:
        over["shard_timeout_s"] = float(shard_timeout) or None
    if scheduler is not None:
        if executor not in (None, "dask"):
            raise UserError(f"--scheduler: a Dask scheduler address, only with --executor dask (got {executor!r})")
        executor = "dask"
        over["options"] = {"scheduler": scheduler}
    if executor is not None:
        over["executor"] = executor
    if workers is not None:
        over["workers"] = workers
    return over or None


@main.command()
@config_opt
@click.option("--run-dir", required=True, type=click.Path(file_okay=False), help="Run directory (created if missing).")
@click.option("--iterations", default=1, show_default=True, type=click.IntRange(1, 100))
@click.option("--no-progress", is_flag=True)
@execution_opts
@_fail_cleanly
def run(config_path, run_dir, iterations, no_progress, executor, scheduler, workers, shard_timeout):
    """Run ITERATIONS more iterations of a run's method (gtl.method; GTL-0's iteration 0 is Regression)."""
    from orchestrator.iteration import run_iterations
    from orchestrator.methods.base import RunComplete

    execution = _execution_overrides(executor, scheduler, workers, shard_timeout)
    with _locked_run(run_dir, config_path, show_progress=not no_progress, execution=execution) as r:
        try:
            for summary in run_iterations(r, iterations):  # one lock, one Run for all of them
                _print_iteration(summary)
        except RunComplete as exc:
            click.echo(str(exc))


def _print_iteration(s: dict) -> None:
    g = s.get("guidance") or {}
    extra = f", rho*D/J median {g['median_rho_D_over_J']:.3g}" if g else ""
    click.echo(f"iteration {s['iteration']} ({s['label']}): {s['counts']} starts {s['starts']}{extra}; "
               f"solve {s['solve_wall_s']:.1f} s, train {s['train_wall_s']:.1f} s ({_train_line(s['train'])}) "
               f"-> {s['run_dir']}")


def _train_line(t: dict) -> str:
    """Selected step (of those run), its validation metric and loss; old summaries show the epoch."""
    if t.get("best_step") is None:
        return f"best epoch {t['best_epoch']}, val loss {t['best_val_loss']:.4g}"
    metric = t.get("best_val_metric")
    m = f", val metric {metric:.4g}" if metric is not None else ""
    return f"step {t['best_step']}/{t.get('steps_run')} by {t.get('selected_by')}{m}, val loss {t['best_val_loss']:.4g}"


@main.command()
@config_opt
@click.option("--run-dir", required=True, type=click.Path(file_okay=False))
@click.option("--no-progress", is_flag=True)
@execution_opts
@_fail_cleanly
def iteration(config_path, run_dir, no_progress, executor, scheduler, workers, shard_timeout):
    """Run the next iteration of a run directory (what `make iteration` calls)."""
    from orchestrator.iteration import next_iteration
    from orchestrator.methods.base import RunComplete

    execution = _execution_overrides(executor, scheduler, workers, shard_timeout)
    with _locked_run(run_dir, config_path, show_progress=not no_progress, execution=execution) as r:
        try:
            _print_iteration(next_iteration(r))
        except RunComplete as exc:
            click.echo(str(exc))


@main.command()
@config_opt
@click.option("--tasks", "n_tasks", required=True, type=click.IntRange(1, None), help="Number of tasks to sample.")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Output folder (a run directory).")
@click.option("--seed", default=None, type=int, help="Sampling seed (default: the config's gtl.seed).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON summary.")
@_fail_cleanly
def solve(config_path, n_tasks, out, seed, as_json):
    """Solve sampled tasks (original problems, no learning), write shards, summarise."""
    from gtl_pipeline.config import load_config
    from orchestrator.solve import solve_stage
    from orchestrator.tasks import write_tasks
    from storage import summarize

    overrides = {"gtl.n_tasks": n_tasks}
    if seed is not None:
        overrides["gtl.seed"] = seed
    cfg = load_config(config_path, overrides)
    with _locked_run(out, config=cfg, show_progress=not as_json) as r:  # a second command on it refuses
        rd = r.rd
        t0 = time.perf_counter()
        shards = write_tasks(r, rd.shards_of(0, "tasks"), r.method.fresh_tasks(r, 0), 0)
        solve_stage(r, 0, shards)
        wall = time.perf_counter() - t0
    full = summarize(rd.trajectories_dir(0))
    if as_json:
        _echo_json({"out": str(rd.root), "wall_s": wall, **full["trajectories"]})
    else:
        from storage import format_summary

        click.echo(format_summary(full))
        click.echo(f"{n_tasks} tasks in {wall:.1f} s wall -> {rd.root}")


@main.group()
def worker():
    """Commands a cluster job runs."""


@worker.command("solve-shard")
@click.argument("shard", type=click.Path(exists=True, dir_okay=False))
@click.option("--out", default=None, type=click.Path(dir_okay=False),
              help="Output trajectory shard (default: ../trajectories/<name> next to the task shard's folder).")
@click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False),
              help="Config with the problem section (default: the run's config.yaml above the shard).")
@click.option("--record", is_flag=True,
              help="Record the output in the manifest of the run it lies in (what `gtl submit` scripts do).")
@_fail_cleanly
def solve_shard_cmd(shard, out, config_path, record):
    """Solve one task shard into one trajectory shard (+ MCAP); prints the worker's JSON report."""
    from gtl_pipeline.config import load_config
    from storage.run_dir import config_above, default_trajectory_path
    from workers.solve_shard import solve_shard

    shard = Path(shard)
    if config_path is None:
        config_path = config_above(shard.resolve())
        if config_path is None:
            raise UserError(f"{shard}: no config.yaml above it; pass --config")
    rd = _verify_worker_inputs(shard, Path(config_path))
    cfg = load_config(config_path)
    if record and rd is not None and json.dumps(cfg.problem, sort_keys=True) != json.dumps(
            rd.config().get("problem"), sort_keys=True):
        raise UserError(f"--config {config_path}: its problem section differs from the run's ({rd.root}); "
                        "an output recorded in the run must solve the run's own problem")
    out = Path(out) if out else default_trajectory_path(shard)
    report = solve_shard(shard, out, cfg.problem, warm_from_targets=cfg.gtl.warm_start_from_targets)
    if record:
        from orchestrator.submit import record_worker_output

        record_worker_output(report.to_dict())
    _echo_json(report.to_dict())


def _verify_worker_inputs(shard: Path, config_path: Path) -> None:
    """A task shard inside a run is solved only as the manifest recorded it, with the run's own
    config.yaml: a flipped input or an edited config would make the job solve another problem."""
    from storage.run_dir import find_run

    rd = find_run(shard)
    if rd is None:
        return None
    rd.verify(shard, required=True)
    if config_path.resolve() == rd.config_file.resolve():
        rd.verify_config_yaml()
    return rd


@main.command()
@click.option("--run-dir", required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--iteration", "k", required=True, type=click.IntRange(0, None))
@_fail_cleanly
def train(run_dir, k):
    """(Re)train W^k on iteration k's stored trajectories and republish the targets of iteration k+1."""
    with _locked_run(run_dir, create=False, solves=False) as r:  # a second command on the same run refuses
        _train(r, k)


def _train(ctx, k):
    from orchestrator.tasks import publish_targets
    from orchestrator.train import train_stage

    rd, method = ctx.rd, ctx.method
    if rd.iteration_state(k + 1) is not None:
        raise UserError(f"iteration {k + 1} already solved W^{k}'s targets; retraining W^{k} would orphan them "
                        f"(start a new run directory instead)")
    for j in method.training_iterations(k):  # refuse corrupt data before spending any time
        rd.shards_of(j, "trajectories").verified()
    summary = train_stage(ctx, k, method.training_iterations(k), method.init_from(k))
    rd.retire_targets(k)  # targets of the previous W^k: kept aside, never overwritten
    if method.guided(k + 1):
        publish_targets(ctx, k, method.tasks(ctx, k + 1), method.rho(k + 1))
    _echo_json(summary)


@main.command()
@click.option("--run-dir", required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--no-control", is_flag=True, help="Skip the Regression data-size control.")
@click.option("--json", "as_json", is_flag=True)
@click.option("--split", type=click.Choice(["test", "validation"]), default="test", show_default=True,
              help="Held-out test tasks (report) or validation tasks (choose settings).")
@click.option("--originals-from", type=click.Path(exists=True, file_okay=False), default=None,
              help="Copy the held-out original optima from this run (same problem and split) instead of solving them.")
@_fail_cleanly
def evaluate(run_dir, no_control, as_json, split, originals_from):
    """Held-out errors of every iteration's network (vs original optimum and vs guided solution).

    `--split validation` evaluates on the validation tasks (evaluation.validation_seed): use it for
    every choice of settings; the test split is for reporting only."""
    from orchestrator.evaluation import evaluate_run, format_evaluation

    with _locked_run(run_dir, create=False, show_progress=not as_json) as r:  # a second command refuses
        result = evaluate_run(r, control=not no_control, split=split, originals_from=originals_from)
    if as_json:
        _echo_json(result)
    else:
        click.echo(format_evaluation(result))


@main.command()
@click.argument("run_dirs", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--out", default=None, type=click.Path(file_okay=False),
              help="Output folder (default: RUN_DIR/report of the first run).")
@click.option("--sweep", "n_sweep", default=101, show_default=True, type=click.IntRange(3, 2000),
              help="Tasks along the continuity sweep (solved once, then reused).")
@click.option("--sweep-param", default=None, metavar="NAME",
              help="Task parameter of the continuity sweep (default: the problem's).")
@click.option("--sweep-range", nargs=2, type=float, default=None, metavar="LOW HIGH",
              help="Range of the sweep, inside the declared one (default: the test split's range).")
@click.option("--sweep-at", multiple=True, metavar="NAME=VALUE",
              help="Fix another task parameter along the sweep (repeatable; the rest at the centre).")
@click.option("--map", "map_params", nargs=2, default=None, metavar="PX PY",
              help="Also draw the map of jumps over two task parameters (N^2 original + N^2 guided solves).")
@click.option("--map-grid", default=None, type=int, metavar="N",
              help="Cells per axis of --map (default 10, at least 2).")
@click.option("--no-progress", is_flag=True)
@_fail_cleanly
def report(run_dirs, out, n_sweep, sweep_param, sweep_range, sweep_at, map_params, map_grid, no_progress):
    """Figures and a Markdown summary of evaluated runs (several RUN_DIRS: seeds of one setting).

    `--map PX PY` adds the map of jumps over two task parameters (fig_map2d.png): original optima,
    the last model's guided solutions and every model's predictions on an N x N grid, with their
    discontinuities counted. The solves are stored in the run's evaluation folder (resumable)."""
    from orchestrator.report import MAP_GRID, write_report

    at = {}
    for item in sweep_at:
        name, sep, value = item.partition("=")
        try:
            number = float(value)
        except ValueError:
            number = None
        if not sep or not name.strip() or number is None:
            raise UserError(f"--sweep-at: expected NAME=VALUE with a number, got {item!r}")
        at[name.strip()] = number
    if map_grid is not None and map_params is None:
        raise UserError("--map-grid: only with --map PX PY")
    with _locked_run(run_dirs[0], create=False, show_progress=not no_progress) as r:
        path = write_report([r, *run_dirs[1:]], out, n_sweep=n_sweep, sweep_param=sweep_param,
                            sweep_range=sweep_range, sweep_at=at, map_params=map_params,
                            map_grid=MAP_GRID if map_grid is None else map_grid)
    click.echo(f"wrote {path}")


@main.command()
@click.argument("path", type=click.Path(exists=True))
@click.option("--json", "as_json", is_flag=True)
@_fail_cleanly
def inspect(path, as_json):
    """Summarise a shard, an iteration folder or a run: statuses, solve times, task ranges, schema."""
    from storage import format_summary, summarize

    summary = summarize(path)
    if as_json:
        _echo_json(summary)
    else:
        click.echo(format_summary(summary))


def _parse_tau_items(tau_items) -> dict[str, float]:
    """--tau name=value items -> {name: value}: each name once, each value a finite number (UserError);
    `gtl predict` and `gtl plan` parse tau with it."""
    import math

    given = {}
    for item in tau_items:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise UserError(f"--tau {item!r}: expected name=value")
        if name in given:
            raise UserError(f"--tau {name}: given more than once")
        try:
            v = float(value)
        except ValueError:
            raise UserError(f"--tau {name}: {value!r} is not a number") from None
        if not math.isfinite(v):
            raise UserError(f"--tau {name}: must be a finite number, got {value!r}")
        given[name] = v
    return given


@main.command()
@click.option("--checkpoint", required=True, type=click.Path(exists=True, dir_okay=False))
@click.option("--tau", "tau_items", multiple=True, help="name=value, one per task parameter.")
@click.option("--out", type=click.Path(dir_okay=False), help="Write X [L_T, p] and T to this .npz.")
@click.option("--allow-extrapolation", is_flag=True, help="Predict for a task outside the ranges trained on.")
@click.option("--json", "as_json", is_flag=True)
@_fail_cleanly
def predict(checkpoint, tau_items, out, allow_extrapolation, as_json):
    """Predict the trajectory of one task with a trained network."""
    given = _parse_tau_items(tau_items)  # parsed before the checkpoint is loaded: a typo fails fast

    from gtl_pipeline.training import load_checkpoint
    from storage.checkpoints import verify_checkpoint
    from storage.run_dir import verify_in_run

    verify_in_run(checkpoint)  # against the manifest of the run it lies in
    verify_checkpoint(checkpoint)  # against the digest it carries (a lone file too); names a non-checkpoint
    net, meta = load_checkpoint(checkpoint)
    names = meta.get("param_names") or []
    missing = [n for n in names if n not in given]
    unknown = [n for n in given if n not in names]
    if missing or unknown:
        raise UserError(f"--tau: missing {missing}, unknown {unknown}; parameters are {names}")
    tau = np.array([[given[n] for n in names]])
    low, high = meta.get("param_low"), meta.get("param_high")
    if low is None or high is None or len(low) != len(names) or len(high) != len(names):
        in_range = None
        click.echo(f"warning: {checkpoint} records no task ranges (written before they were stored): the range it "
                   "was trained on is unknown, so tau is not checked against it", err=True)
    else:
        outside = [f"{n}={v:g} is outside [{lo:g}, {hi:g}]" for n, v, lo, hi in zip(names, tau[0], low, high)
                   if not lo <= v <= hi]
        in_range = not outside
        if outside and not allow_extrapolation:
            raise UserError(f"--tau {outside[0]}, the range the network was trained on "
                            "(pass --allow-extrapolation to predict anyway)")
    X, T = net.predict(tau)
    if not (np.all(np.isfinite(X)) and np.all(np.isfinite(T))):
        raise UserError(f"{checkpoint}: the prediction for this task is not finite")
    if out:
        np.savez(out, X=X[0], T=T[0], tau=tau[0], state_names=np.array(meta.get("state_names", [])))
    if as_json or not out:
        click.echo(json.dumps({"T": float(T[0]), "X": X[0].tolist(), "state_names": meta.get("state_names"),
                               "tau": dict(zip(names, tau[0].tolist())), "in_training_range": in_range},
                              indent=1, allow_nan=False))


@main.command()
@click.option("--checkpoint", type=click.Path(exists=True, dir_okay=False), help="A checkpoint file.")
@click.option("--run-dir", type=click.Path(exists=True, file_okay=False),
              help="A run directory: its latest recorded checkpoint (or --iteration's) and its config.")
@click.option("--iteration", "k", type=click.IntRange(0, None), default=None, help="With --run-dir: plan with W^k.")
@click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="For a checkpoint outside any run: the config it was trained with (its problem section gives "
                   "U, extras and --repair).")
@click.option("--tau", "tau_items", multiple=True, help="name=value, one per task parameter.")
@click.option("--repair", is_flag=True, help="Solve the original NLP from the prediction, with a bounded budget.")
@click.option("--repair-iterations", type=click.IntRange(1, 100000), default=5, show_default=True,
              help="Solver iterations the repair may use.")
@click.option("--allow-extrapolation", is_flag=True, help="Plan for a task outside the task ranges.")
@click.option("--out", type=click.Path(dir_okay=False), help="Write the step's arrays (X, T, U, extras) to this .npz.")
@click.option("--json", "as_json", is_flag=True, help="Print the step as one JSON object.")
@_fail_cleanly
def plan(checkpoint, run_dir, k, config_path, tau_items, repair, repair_iterations, allow_extrapolation, out,
         as_json):
    """One executable step for a task: the network's prediction, its torques and extras, optionally
    repaired by a few iterations of the original NLP (gtl_pipeline/planner.py)."""
    if bool(checkpoint) == bool(run_dir):
        raise UserError("give exactly one of --checkpoint or --run-dir")
    if k is not None and not run_dir:
        raise UserError("--iteration: only with --run-dir (a checkpoint file is one iteration)")
    if config_path and run_dir:
        raise UserError("--config: only with --checkpoint outside a run (a run directory's own config is used)")
    given = _parse_tau_items(tau_items)  # before anything is loaded: a typo fails fast

    from gtl_pipeline.planner import PlanInputError, Planner, PlannerError

    try:
        planner = Planner.load(run_dir or checkpoint, iteration=k, problem_config=config_path, torch_threads=1)
        step = planner.plan(given, repair=repair, repair_iterations=repair_iterations,
                            allow_extrapolation=allow_extrapolation)
    except PlannerError as exc:  # PlanInputError messages start with "tau": the flag is --tau
        raise UserError(("--" if isinstance(exc, PlanInputError) else "") + _one_line(exc)) from None
    if out:
        arrays = {"X": step.X, "T": step.T, "X_predicted": step.X_predicted, "T_predicted": step.T_predicted,
                  "tau": np.array(list(step.tau.values())), "param_names": np.array(list(step.tau)),
                  "state_names": np.array(step.state_names)}
        if step.U is not None:
            arrays.update(U=step.U, control_names=np.array(step.control_names))
        arrays.update({f"extra_{name}": v for name, v in (step.extras or {}).items()})
        np.savez(out, **arrays)
    if as_json:
        d = step.to_dict()
        d.update(checkpoint=planner.source, iteration=planner.iteration, moved_unit=planner.metric_unit)
        click.echo(json.dumps(d, indent=1, allow_nan=False))
        return
    click.echo(_plan_summary(step, planner) + (f"\nwrote {out}" if out else ""))


def _plan_summary(step, planner) -> str:
    """A few readable lines of a Step (the arrays are in --json or --out)."""
    tau = ", ".join(f"{n}={v:g}" for n, v in step.tau.items())
    lines = [f"{planner.source} (iteration {planner.iteration}): {tau}",
             f"prediction: T = {step.T_predicted:.4g} s, X [{step.X.shape[0]}, {step.X.shape[1]}], "
             f"{step.latency_s * 1e3:.3f} ms" + ("" if step.in_range in (None, True) else " (extrapolated)")]
    if step.repair_budget is not None:
        unit = f" {planner.metric_unit}" if planner.metric_unit else ""
        lines.append(f"repair: {'converged' if step.converged else 'NOT converged'} ({step.status}) in "
                     f"{step.repair_iterations}/{step.repair_budget} iterations, {step.repair_cpu_s * 1e3:.1f} ms CPU; "
                     f"moved {step.moved:.3g}{unit}; T = {step.T:.4g} s" + ("" if step.repaired else
                                                                             "; X is the prediction"))
    if step.U is None:
        lines.append("U, extras: none (no problem options: give the run directory or --config)")
    else:
        extras = ", ".join(f"{k} {list(v.shape)}" for k, v in (step.extras or {}).items())
        lines.append(f"U [{step.U.shape[0]}, {step.U.shape[1]}] ({', '.join(step.control_names)})"
                     + (f"; extras: {extras}" if extras else ""))
    return "\n".join(lines)


@main.command("export")
@click.option("--checkpoint", required=True, type=click.Path(exists=True, dir_okay=False))
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Output folder (created).")
@click.option("--format", "fmt", type=click.Choice(["torchscript", "onnx", "all"]), default="all", show_default=True)
@click.option("--json", "as_json", is_flag=True, help="Print predictor.json's content.")
@_fail_cleanly
def export_cmd(checkpoint, out_dir, fmt, as_json):
    """Export a checkpoint's predictor (tau -> X, T in physical units) as TorchScript and/or ONNX, each
    checked against the network to 1e-6 (gtl_pipeline/export.py; the C-callable path is documented there)."""
    from gtl_pipeline.export import FORMATS, ExportError, export_checkpoint

    try:
        summary = export_checkpoint(checkpoint, out_dir, FORMATS if fmt == "all" else (fmt,))
    except ExportError as exc:
        raise UserError(_one_line(exc)) from None
    if as_json:
        _echo_json(summary)
        return
    for name, info in summary["files"].items():
        click.echo(f"{name}: {Path(out_dir) / info['file']} (max error vs the network {info['max_abs_err']:.2g} "
                   f"absolute, {info['max_scaled_err']:.2g} scaled)")
    click.echo(f"wrote {Path(out_dir) / 'predictor.json'}")

@main.command()
@click.option("--run-dir", type=click.Path(exists=True, file_okay=False), help="Figure of a run's evaluation.")
@click.option("--shard", type=click.Path(exists=True, dir_okay=False), help="Figure of one stored trajectory.")
@click.option("--task-id", type=int, default=None, help="With --shard: which trajectory (default: the first solved).")
@click.option("--out", required=True, type=click.Path(dir_okay=False), help="PNG (or any matplotlib format).")
@_fail_cleanly
def plot(run_dir, shard, task_id, out):
    """Draw a figure: a run's held-out errors and predictions, or one stored trajectory."""
    if bool(run_dir) == bool(shard):
        raise UserError("give exactly one of --run-dir or --shard")
    if run_dir:
        from orchestrator.evaluation import evaluation_figure

        fig = evaluation_figure(run_dir)
    else:
        fig = _trajectory_figure(shard, task_id)
    fig.savefig(out, dpi=120)
    click.echo(f"wrote {out}")


def _trajectory_figure(shard, task_id):
    from gtl_pipeline.problems.registry import get_bundle
    from storage import read_trajectory_shard

    from storage.run_dir import verify_in_run

    verify_in_run(shard)
    meta, batch = read_trajectory_shard(shard)
    ok = np.flatnonzero(batch.converged)
    if task_id is None:
        if not ok.size:
            raise UserError(f"{shard}: no solved trajectory")
        i = int(ok[0])
    else:
        hits = np.flatnonzero(batch.task_id == task_id)
        if not hits.size:
            raise UserError(f"{shard}: no task {task_id}")
        i = int(hits[0])
    tau = dict(zip(meta.param_names, batch.tau[i].tolist()))
    fig = get_bundle(meta.problem).figure(batch.X[i], batch.T[i], tau, U=batch.U[i],
                                          extras={k: v[i] for k, v in batch.extras.items()},
                                          state_names=meta.state_names)
    fig.suptitle(f"{meta.problem} task {int(batch.task_id[i])}: " + (fig._suptitle.get_text() if fig._suptitle else ""),
                 fontsize="small")
    return fig


@main.command()
@click.argument("path", type=click.Path(exists=True))
@click.option("--json", "as_json", is_flag=True)
@_fail_cleanly
def validate(path, as_json):
    """Re-check stored trajectories numerically, with the problem's own validator (independent of the NLP)."""
    from orchestrator.validate import validate_shard

    from storage.run_dir import trajectory_shards_under

    paths, n_found = trajectory_shards_under(path)
    if not paths:
        what = f"only task shards ({n_found})" if n_found else "no shard_*.parquet files"
        raise UserError(f"{path}: no trajectory shards to validate ({what}); `gtl validate` checks solved "
                        "trajectories: give a trajectory shard, a trajectories folder or a run")
    results = [validate_shard(p) for p in paths]
    n = sum(r["n"] for r in results)
    passed = sum(r["n_passed"] for r in results)
    summary = {"path": str(path), "shards": results, "n": n, "n_passed": passed,
               "pass_fraction": passed / n if n else float("nan")}
    if as_json:
        _echo_json(summary)
        return
    for r in results:
        for t in r["trajectories"]:
            if not t["passed"]:
                worst = ", ".join(f"{k}={t['violations'].get(k)}" for k in t["failed"])
                click.echo(f"{r['path']} task {t['task_id']}: FAIL {worst}")
    click.echo(f"{passed}/{n} trajectories pass ({summary['pass_fraction']:.1%})")


@main.command()
@click.argument("run_dir", type=click.Path(exists=True, file_okay=False))
@_fail_cleanly
def repair(run_dir):
    """Recover a run whose manifest was lost or is corrupt: restore the previous version, or rebuild
    it from the verified files (the next `gtl iteration` re-verifies and recomputes what is missing)."""
    from storage import RunDir

    rd = RunDir(run_dir)
    with rd.exclusive():
        click.echo(rd.repair())


@main.command()
@click.option("--run-dir", required=True, type=click.Path(file_okay=False),
              help="Run directory (created from --config if it is not a run yet).")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="Config of a new run (validated, then the run is created); for an existing run, its own config "
                   "with the execution section to use (its slurm setup lines are printed into the script; a run "
                   "directory's stored ones never are).")
@click.option("--iteration", "k", default=None, type=click.IntRange(0, None),
              help="Which iteration's shards (default: the next one to run).")
@click.option("--print-script", is_flag=True,
              help="Print the sbatch array script (one shard per element) instead of writing it into the run.")
@click.option("--partition", default=None, help="--partition (default: execution.options.partition, if slurm).")
@click.option("--time", "time_min", default=None, type=click.IntRange(1, None), help="--time per shard job, minutes.")
@click.option("--mem", default=None, help="--mem per shard job, e.g. 4G.")
@_fail_cleanly
def submit(run_dir, config_path, k, print_script, partition, time_min, mem):
    """Prepare an iteration's shards for a site's own batch tooling: creates the run from --config
    if needed, writes the task shards and a plain sbatch array script (`gtl run --executor slurm`
    submits and waits by itself)."""
    from orchestrator.submit import array_script, plan_iteration
    from storage.atomic import atomic_write_bytes

    # a new run only from an explicit --config (validated, then created)
    with _locked_run(run_dir, config_path, show_progress=False, create=config_path is not None) as r:
        plan = plan_iteration(r, k)
        flags = {key: v for key, v in (("partition", partition), ("time", time_min), ("mem", mem)) if v is not None}
        script = array_script(plan, flags)
        if not print_script:
            path = r.rd.job_script_path(plan.iteration)
            atomic_write_bytes(path, script.encode())
    if print_script:
        click.echo(script, nl=False)
        return
    click.echo(f"wrote {path} ({len(plan.shards)} shard(s) of iteration {plan.iteration}); submit it with "
               f"`sbatch {path}`, then `gtl iteration --run-dir {r.rd.root}` trains on what the jobs recorded")


# `gtl simulate`: closed-loop walks of planned steps (gtl_pipeline/simulation/command.py; MuJoCo is
# imported only when the command runs)
from gtl_pipeline.simulation.command import simulate  # noqa: E402

main.add_command(simulate)


if __name__ == "__main__":
    sys.exit(main())
