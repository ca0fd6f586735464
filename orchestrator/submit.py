"""A plain sbatch array script for one iteration's shards, for sites with their own tooling.

`gtl submit --print-script --run-dir R [--config C] [--iteration k]` creates the run from C when R
is not one yet (validated first, under the run lock), writes iteration k's task shards (as
`gtl iteration` would), moves stale outputs aside, and prints a script whose array element i runs

    python -m orchestrator.cli worker solve-shard <task shard i> --out <trajectory shard i> --record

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

from orchestrator.errors import StageError
from orchestrator.executors.base import WORKER_ENV
from orchestrator.solve import pending_shards, record_solved
from orchestrator.tasks import task_shards_for

SBATCH_KEYS = ("partition", "time", "mem", "account", "qos")


class NothingToSubmit(StageError):
    """Every shard of the iteration is already solved."""


@dataclass(frozen=True)
class ArrayPlan:
    run_dir: Path
    iteration: int
    shards: list[tuple[Path, Path]]  # (task shard, trajectory shard), one per array element
    options: dict  # the run's execution.options when its executor is 'slurm' (partition, time, ...)


def plan_iteration(run, iteration: int | None = None) -> ArrayPlan:
    """Write iteration k's task shards if needed and list the (task, output) pairs still to solve."""
    rd = run.rd
    nxt = rd.next_iteration()
    k = nxt if iteration is None else int(iteration)
    if k > nxt:
        raise StageError(f"--iteration {k}: iteration {nxt} is not done yet (submit iteration {nxt} first, "
                         f"then train it with `gtl iteration`)")
    pairs = [(ts, out) for _, ts, out in pending_shards(rd.shards_of(k, "trajectories"), task_shards_for(run, k))]
    if not pairs:
        raise NothingToSubmit(f"iteration {k} of {rd.root}: every shard is solved; nothing to submit "
                              f"(`gtl iteration --run-dir {rd.root}` goes on from there)")
    rd.job_log_dir().mkdir(exist_ok=True)  # Slurm does not create the folders of --output
    execution = run.cfg.execution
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
    from storage import RunDir

    logs = RunDir(plan.run_dir).job_log_dir()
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
        f'exec {shlex.quote(python)} -m orchestrator.cli worker solve-shard "$TASK" --out "$OUT" --record',
        "",
    ]
    return "\n".join(lines)


def record_worker_output(report: dict) -> Path:
    """Record a worker's output (Parquet + MCAP) in the manifest of the run it lies in.

    The same entry `solve_stage` records for a shard it dispatched; the manifest update is flock'd,
    so every job of an array may record at once."""
    from storage import RunDirError
    from storage.run_dir import find_run

    out = Path(report["output"]).absolute()
    rd = find_run(out)
    if rd is None:
        raise RunDirError(f"--record: {out} is not inside a run directory (no manifest.json above it)")
    where = rd.locate(out)
    if where is None or where[1] != "trajectories":
        raise RunDirError(f"--record: {out} is not a trajectory shard of {rd.root} "
                          "(iter_NNN/trajectories/shard_*.parquet)")
    record_solved(rd.shards_of(where[0], "trajectories"), [{**report, "output": str(out)}])
    return rd.root
