"""A plain sbatch array script for one iteration's shards, for sites with their own tooling.

`gtl submit --print-script --run-dir R [--iteration k]` writes iteration k's task shards (as
`gtl iteration` would), moves stale outputs aside, and prints a script whose array element i runs

    python -m gtl_pipeline.cli worker solve-shard <task shard i> --out <trajectory shard i> --record

for the shards not yet solved. The shard list is embedded in the script (no side file to lose).
`--record` makes each job record its output in the run's manifest (a flock'd update, safe from many
jobs at once), so that the next `gtl iteration --run-dir R` finds the shards solved and goes on with
training. The run directory must be on a filesystem the compute nodes share, at the same path.
"""
from __future__ import annotations

import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

from orchestrator.stages import StageError, record_solved

LOG_FOLDER = "slurm_logs"
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
SBATCH_KEYS = ("partition", "time", "mem", "account", "qos")


class NothingToSubmit(StageError):
    """Every shard of the iteration is already solved."""


@dataclass(frozen=True)
class ArrayPlan:
    run_dir: Path
    iteration: int
    shards: list[tuple[Path, Path]]  # (task shard, trajectory shard), one per array element
    options: dict  # the run's execution.options when its executor is 'slurm' (partition, time, ...)


def plan_iteration(run_dir, iteration: int | None = None, config_path=None) -> ArrayPlan:
    """Write iteration k's task shards if needed and list the (task, output) pairs still to solve."""
    from orchestrator.iteration import task_shards_for
    from orchestrator.methods import get_method
    from orchestrator.stages import open_run

    ctx = open_run(run_dir, config_path, show_progress=False)
    rd, method = ctx.rd, get_method(ctx.cfg)
    nxt = rd.next_iteration()
    k = nxt if iteration is None else int(iteration)
    if k > nxt:
        raise StageError(f"--iteration {k}: iteration {nxt} is not done yet (submit iteration {nxt} first, "
                         f"then train it with `gtl iteration`)")
    task_shards = task_shards_for(ctx, method, k)
    out = rd.shards_of(k, "trajectories")
    out.folder.mkdir(parents=True, exist_ok=True)
    pairs = []
    for i, ts in enumerate(task_shards):
        if out.is_complete(i):
            continue
        out.prepare(i)
        out.prepare_mcap(i)
        pairs.append((Path(ts), out.path(i)))
    if not pairs:
        raise NothingToSubmit(f"iteration {k} of {rd.root}: every shard is solved; nothing to submit "
                              f"(`gtl iteration --run-dir {rd.root}` goes on from there)")
    (rd.root / LOG_FOLDER).mkdir(exist_ok=True)  # Slurm does not create the folders of --output
    execution = ctx.cfg.execution
    options = dict(execution.options) if execution.executor == "slurm" else {}
    if options:  # setup lines of a run directory's stored config are not printed into a script to run
        from orchestrator.executors import get_backend
        from orchestrator.executors.base import check_trusted

        check_trusted(get_backend("slurm"), options, execution.stored_options, rd.root)
    return ArrayPlan(rd.root, k, pairs, options)


def _sbatch(key: str, value) -> str:
    return f"#SBATCH --{key.replace('_', '-')}={shlex.quote(str(value))}"


def array_script(plan: ArrayPlan, options: dict | None = None, python: str | None = None) -> str:
    """The sbatch script of `plan` (options: partition, time [min], mem, account, qos, cpus_per_task,
    array_parallelism, setup [shell lines], additional {flag: value}: the 'slurm' executor's options),
    over the run's own slurm options."""
    options = {**plan.options, **(options or {})}
    python = python or sys.executable
    n = len(plan.shards)
    par = options.get("array_parallelism")
    logs = plan.run_dir / LOG_FOLDER
    lines = [
        "#!/bin/bash",
        f"# gtl: iteration {plan.iteration} of {plan.run_dir}: {n} shard(s), one per array element.",
        "# Submit with `sbatch <this file>`; once the array has finished, `gtl iteration --run-dir "
        f"{shlex.quote(str(plan.run_dir))}` trains on the shards it recorded.",
        "# The run directory and the Python environment must be on a filesystem the compute nodes share.",
        _sbatch("job_name", options.get("job_name", f"gtl-iter{plan.iteration:03d}")),
        _sbatch("array", f"0-{n - 1}" + (f"%{int(par)}" if par else "")),
        _sbatch("output", logs / "%A_%a.out"),
        _sbatch("error", logs / "%A_%a.err"),
        _sbatch("ntasks", 1),
        _sbatch("cpus_per_task", int(options.get("cpus_per_task", 1))),
    ]
    lines += [_sbatch(k, options[k]) for k in SBATCH_KEYS if options.get(k) is not None]
    lines += [_sbatch(k, v) for k, v in sorted((options.get("additional") or {}).items())]
    lines += ["", "set -euo pipefail"]
    lines += [f"export {k}={v}" for k, v in WORKER_ENV.items()]
    lines += list(options.get("setup") or [])
    lines += ["", "# task shard, trajectory shard: array element i is the pair at 2i, 2i+1", "SHARDS=("]
    lines += [f"  {shlex.quote(str(t))} {shlex.quote(str(o))}" for t, o in plan.shards]
    lines += [
        ")",
        'TASK="${SHARDS[$((2 * SLURM_ARRAY_TASK_ID))]}"',
        'OUT="${SHARDS[$((2 * SLURM_ARRAY_TASK_ID + 1))]}"',
        f'exec {shlex.quote(python)} -m gtl_pipeline.cli worker solve-shard "$TASK" --out "$OUT" --record',
        "",
    ]
    return "\n".join(lines)


def record_worker_output(report: dict) -> Path:
    """Record a worker's output (Parquet + MCAP) in the manifest of the run it lies in.

    The same entry `solve_stage` records for a shard it dispatched; the manifest update is flock'd,
    so every job of an array may record at once."""
    from storage import RunDir, RunDirError

    out = Path(report["output"]).absolute()
    root = next((p for p in out.parents if (p / "manifest.json").is_file()), None)
    if root is None:
        raise RunDirError(f"--record: {out} is not inside a run directory (no manifest.json above it)")
    rel = out.relative_to(root).parts
    if len(rel) != 3 or not rel[0].startswith("iter_") or not rel[0][5:].isdigit() or rel[1] != "trajectories":
        raise RunDirError(f"--record: {out} is not a trajectory shard of {root} "
                          "(iter_NNN/trajectories/shard_*.parquet)")
    record_solved(RunDir(root).shards_of(int(rel[0][5:]), "trajectories"), [{**report, "output": str(out)}])
    return root
