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

Before it starts anything, every experiment prints its PLAN: each run it makes or resumes (name,
method, N, iterations, seed) and, per stage, the solves left by kind (original solves: tasks x the
problem's multistart k; guided from a prediction; full GTL's re-solves from the previous iterate;
guided from the cold guess; repairs of evaluation.repair_iterations) and the gradient steps left,
counted from the config and what the method and `orchestrator.evaluation.evaluate_run` will run,
minus what the root already holds (finished iterations, recorded shards of every evaluation set,
existing checkpoints). Then an estimate in CPU hours and in wall hours for the executor's workers:
the CPU seconds per solve by kind are the means of the `solve_time_s` column of the trajectory
shards already in --root where it has some of that kind, else the per-problem defaults of
DEFAULT_COSTS (each with its source); the training's seconds per step come from the runs'
training.json likewise. After each run's iterations and each evaluation one progress line: runs
done / total, the CPU hours of the solves so far (the shards' solve_time_s) against the estimate,
and the estimate of what is left, re-planned from the root. `--dry-run` prints the plan (and, with
the slurm executor, the sbatch script submitit would submit for the first iteration left) and exits
0 without solving or writing anything. Bad input (an unknown --set section, N < 2, a --root that is
a file, a config the run would refuse) is one line and exit status 2.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import textwrap
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


OVERRIDES: dict[str, dict] = {}  # --set section.key=value, applied to every run
EXECUTION: dict = {}  # --executor / --workers / --set execution.*: where this invocation runs (every run)

# CPU seconds per solve by kind (and per gradient step) when --root holds no shard of that kind yet.
# 'original' is per TASK with the problem's multistart k given by `k` (scaled by k'/k for another k);
# 'repair' is for `repair_k` iterations (scaled linearly for another budget).
DEFAULT_COSTS = {
    "talos_walk": {
        "k": 3, "repair_k": 5,
        "original": (7.0, "mean ~7 CPU s per task with multistart k = 3 (issue 16's 156 tasks; README "
                          "'The walking problem': median 3.7, p90 25)"),
        "guided": (1.5, "README 'The solver layer and its speed', end to end: guided solves from W^0's "
                        "predictions, median 1.48 CPU s"),
        "iterate": (0.52, "README walking Table II: full GTL's re-solves from the previous iterate, median "
                          "0.52 CPU s"),
        "cold": (2.0, "one cold start: README 'The solver layer and its speed', cold solves median 2.01 CPU s"),
        "repair": (0.46, "docs/simulation.md: repairs of K = 5 iterations, median 0.46 CPU s"),
        "train": (0.028, "configs/talos_walk.yaml: 1160 trajectories/s on one thread at batch 32"),
    },
    "swingup": {
        "k": 1, "repair_k": 5,
        "original": (0.031, "README Benchmarks, bench_orchestration.py: 30.9 ms per task"),
        "guided": (0.031, "taken as an original solve's 30.9 ms (not measured apart)"),
        "iterate": (0.031, "taken as an original solve's 30.9 ms (not measured apart)"),
        "cold": (0.031, "taken as an original solve's 30.9 ms (not measured apart)"),
        "repair": (0.01, "assumed: 5 of a cold solve's ~15-20 iterations"),
        "train": (0.006, "README Quick start: 30,000 steps in ~3 min on one idle core"),
    },
}
SOLVE_KINDS = ("original", "guided", "iterate", "cold", "repair")
KIND_TEXT = {"original": "original solves (tasks x multistart starts)", "guided": "guided from a prediction",
             "iterate": "guided from the previous iterate (full GTL)", "cold": "guided from the cold guess",
             "repair": "repairs", "train": "gradient steps"}


class CampaignError(Exception):
    """Bad input of the campaign: one line, exit status 2."""


# ------------------------------------------------------------------------------------------ runs
@dataclass
class RunSpec:
    """One run of an experiment: the config this invocation gives it, how far it goes, how it is evaluated."""

    name: str
    cfg: dict
    iterations: int
    split: str = "test"
    control: bool = True
    share_from: tuple[str, ...] = ()  # table2: the test originals are copied from the first of these evaluated


def _config_dict(base: dict, **sections) -> dict:
    cfg = json.loads(json.dumps(base))
    for section, values in [*OVERRIDES.items(), *sections.items()]:
        cfg.setdefault(section, {}).update(values)
    return cfg


def _write_config(root: Path, spec: RunSpec) -> Path:
    path = root / "configs" / f"{spec.name}.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    text = yaml.safe_dump(spec.cfg, sort_keys=False)
    if not path.exists() or path.read_text() != text:
        path.write_text(text)
    return path


def _iterations_of(rd, total: int, max_iterations: int) -> tuple[list[int], int]:
    """(completed iterations, the iterations the run will have): `total`, capped by the run's own
    gtl.max_iterations, or what it holds when the method stopped it (full GTL's ADMM rules)."""
    if not rd.exists():
        return [], min(total, max_iterations)
    manifest = rd.load()
    done = sorted(int(k) for k, v in manifest["iterations"].items() if v.get("state") == "done")
    if done and manifest["iterations"][str(done[-1])].get("stop"):
        return done, len(done)
    return done, max(len(done), min(total, max_iterations))


def _originals_source(root: Path, spec: RunSpec, evaluated=()) -> Path | None:
    """table2: the first run of `spec.share_from` that has been evaluated (its folder has evaluation/, or
    it is in `evaluated`: evaluated earlier in a planned campaign); None: this run solves its own."""
    first = next((n for n in spec.share_from if (root / n / "evaluation").is_dir() or n in evaluated), None)
    return root / first if first is not None and first != spec.name else None


# -------------------------------------------------------------------------------------- the plan
@dataclass
class Item:
    what: str
    kind: str  # one of SOLVE_KINDS, or 'train'
    count: int  # solves (tasks) left, or gradient steps left
    starts: int = 1  # original solves: the problem's multistart k
    sets: int = 1  # solve sets it sums (each one dispatch of its shards: the unit of parallelism)


@dataclass
class Step:
    run: str
    stage: str  # 'iterations', 'evaluation', 'report', 'training'
    items: list[Item] = field(default_factory=list)

    def add(self, what: str, kind: str, count: int, starts: int = 1, sets: int = 1) -> None:
        if count > 0:
            self.items.append(Item(what, kind, int(count), starts, sets))

    def add_many(self, what: str, kind: str, parts: list[tuple[str, int]], starts: int = 1) -> None:
        """One item for several sets of a kind (those with something left), e.g. the guided sets of each model."""
        left = [(label, n) for label, n in parts if n > 0]
        if left:
            self.add(f"{what} {', '.join(label for label, _ in left)}".strip(), kind, sum(n for _, n in left), starts,
                     len(left))


@dataclass
class RunPlan:
    name: str
    header: str
    steps: list[Step]
    notes: list[str] = field(default_factory=list)
    info: dict = field(default_factory=dict)  # what the dry run's sbatch needs


class _Held:
    """What a run directory already holds: its manifest's recorded rows per folder, checkpoint keys."""

    def __init__(self, rd):
        from storage import RunDir

        self.rd = rd if isinstance(rd, RunDir) else RunDir(rd)
        self.manifest = self.rd.load() if self.rd.exists() else {"iterations": {}, "shards": {}}

    def rows(self, folder: str) -> int:
        """Trajectory rows recorded under `folder` (relative to the run, e.g. 'iter_000/trajectories')."""
        prefix = folder.rstrip("/") + "/"
        return sum(int(e.get("rows", 0)) for rel, e in self.manifest["shards"].items()
                   if e.get("kind") == "trajectories" and rel.startswith(prefix) and "/" not in rel[len(prefix):])

    def shards(self, folder: str) -> int:
        prefix = folder.rstrip("/") + "/"
        return sum(1 for rel, e in self.manifest["shards"].items()
                   if e.get("kind") == "trajectories" and rel.startswith(prefix) and "/" not in rel[len(prefix):])

    def eval_rows(self, name: str) -> int:
        return self.rows(f"evaluation/{name}/trajectories")

    def key(self, path: Path) -> str | None:
        """The evaluation's folder key of a checkpoint (its sha256[:10]), None when it does not exist."""
        from storage.atomic import sha256_file

        return sha256_file(path)[:10] if path.is_file() else None

    def training_steps(self, k: int) -> int | None:
        path = self.rd.training_path(k)
        return int(json.loads(path.read_text()).get("steps_run") or 0) if path.exists() else None


def _steps_per_training(cfg, n_tasks: int) -> int:
    """Gradient steps of one training on n_tasks optima (training.steps, or epochs x batches per epoch)."""
    t = cfg.training
    if t.steps:
        return int(t.steps)
    n_train = max(1, int(round(n_tasks * (1.0 - t.val_fraction))))
    return int(t.epochs) * math.ceil(n_train / t.batch_size)


def _parsed(spec: RunSpec, root: Path):
    """(RunConfig, method, notes) of the run as it will run: a new run from the spec's config, an
    existing one from its stored config (CampaignError where the run would refuse the spec's)."""
    from gtl_pipeline.config import parse_config
    from orchestrator.methods import get_method
    from orchestrator.run import with_execution
    from storage import RunDir

    rd = RunDir(root / spec.name)
    notes = []
    new = parse_config(json.loads(json.dumps(spec.cfg)), f"{spec.name} (--config with --set)")
    cfg = new
    if rd.exists():
        stored = rd.config()
        mine = json.loads(json.dumps(new.raw, default=str))
        differing = sorted(k for k in set(stored) | set(mine) if k != "execution" and stored.get(k) != mine.get(k))
        done = rd.completed_iterations()
        if differing and not done:
            raise CampaignError(f"{rd.root} already holds a run with a different config (sections {differing}); "
                                "use another --root or the run's own settings")
        if differing:
            notes.append(f"its stored config differs from this invocation's in {differing}: the stored one is used")
        cfg = parse_config(stored, str(rd.config_file))
    return with_execution(cfg, EXECUTION or None), get_method(cfg), notes


def plan_run(root: Path, spec: RunSpec, evaluated=(), n_sweep: int | None = None) -> RunPlan:
    """What `spec` will solve and train, minus what root/spec.name already holds (module docstring).
    `evaluated`: runs evaluated before this one in the campaign; `n_sweep`: the sweep of a table2
    report when this run is its first (the report's sweep is solved into it)."""
    from gtl_pipeline.problems.multistart import parse as parse_multistart
    from orchestrator.evaluation import SPLITS
    from orchestrator.methods import Method

    cfg, method, notes = _parsed(spec, root)
    held = _Held(root / spec.name)
    rd, ev, N = held.rd, cfg.evaluation, cfg.gtl.n_tasks
    problem = cfg.make_problem()
    ms = parse_multistart((getattr(problem, "opts", None) or {}).get("multistart"))
    k_ms = ms["k"] if ms else 1
    done, total = _iterations_of(rd, spec.iterations, cfg.gtl.max_iterations)
    steps = _steps_per_training(cfg, N)
    header = (f"{spec.name}: method {method.name}, N {N}, iterations {len(done)}/{total} done, seed "
              f"{cfg.gtl.seed} (training seed {cfg.training.seed}), "
              + ("new" if not rd.exists() else "finished" if len(done) >= total else "resumed"))

    it = Step(spec.name, "iterations")
    first_left, solved, guided, trained = None, [], [], []
    for k in range(total):
        if k in done:
            continue
        first_left = k if first_left is None else first_left
        (guided if method.guided(k) else solved).append((f"iter {k}", N - held.rows(f"iter_{k:03d}/trajectories")))
        trained.append((f"W^{k}", steps))
    from_iterate = method.name == "gtl" and cfg.gtl.warm_start_from_iterates
    it.add_many("", "original", solved, k_ms)
    it.add_many("", "iterate" if from_iterate else "guided", guided)
    it.add_many("training", "train", trained)
    if type(method).validation_set is not Method.validation_set:
        # full GTL selects every W^k on the validation tasks' original optima (solved once, in training)
        it.add("validation tasks for model selection", "original",
               ev.n_tasks - held.eval_rows("validation_originals"), k_ms)

    evs = Step(spec.name, "evaluation")
    models = [(method.label(k), rd.checkpoint_path(k), k in done) for k in range(total)]
    # the evaluation (orchestrator.evaluation.evaluate_run's solve sets)
    _, _, prefix = SPLITS[spec.split](ev)
    source = _originals_source(root, spec, evaluated) if spec.share_from else None
    here = held.eval_rows(f"{prefix}originals")
    if source is not None:
        copied = _Held(source).eval_rows(f"{prefix}originals") if (source / "manifest.json").exists() else ev.n_tasks
        notes.append(f"{spec.split} originals copied from {source.name} (--originals-from)")
        here = max(here, copied)
    evs.add(f"{spec.split} tasks", "original", ev.n_tasks - here, k_ms)
    last = total - 1
    if spec.control and last > 0 and method.guided(last):
        chain, j = [], last
        while j is not None:
            chain.append(j)
            j = method.init_from(j)
        known = [held.training_steps(j) for j in chain]
        c_steps = sum(known) if all(s is not None for s in known) else steps * len(chain)
        c_path = rd.control_checkpoint_path(last, c_steps)
        names = [f"control_originals_iter_{k:03d}" for k in range(1, last + 1)]
        evs.add_many("equal-data control: the tasks of", "original",
                     [(f"iter {k}", N - held.eval_rows(n)) for k, n in enumerate(names, 1)], k_ms)
        if not c_path.is_file():
            evs.add(f"equal-data control's training ({len(chain)} x W's budget)", "train", c_steps)
        n_seen = held.rows("iter_000/trajectories") + sum(held.eval_rows(n) for n in names)
        models.append((f"regression_control_{n_seen if c_path.is_file() else N * (last + 1)}tasks", c_path,
                       c_path.is_file()))
    K = ev.repair_iterations
    sets = {"guided": [], "repair": [], "rho0_warm": [], "guided_cold": []}
    for i, (name, path, exists) in enumerate(models):
        key = held.key(path) if exists else None
        left = (lambda folder: ev.n_tasks - (held.eval_rows(folder) if key else 0))  # noqa: E731
        sets["guided"].append((name, left(f"{prefix}guided_{name}_{key}")))
        if K:
            sets["repair"].append((name, left(f"{prefix}repair{K}_{name}_{key}")))
        if i == last:  # the two controls of "vs guided", for the last iteration's model
            sets["rho0_warm"].append((name, left(f"{prefix}control_rho0_warm_{name}_{key}")))
            sets["guided_cold"].append((name, left(f"{prefix}control_guided_cold_{name}_{key}")))
    evs.add_many("from the predictions of", "guided", sets["guided"])
    evs.add_many(f"repairs of {K} iterations of", "repair", sets["repair"])
    evs.add_many("control rho0_warm (rho 0 from the prediction) of", "guided", sets["rho0_warm"])
    evs.add_many("control guided_cold (rho from the cold guess) of", "cold", sets["guided_cold"])
    steps_out = [it, evs]
    if n_sweep is not None:
        rep = Step(spec.name, "report")
        parameter = cfg.bundle.sweep_parameter or problem.task_space.names[0]
        name, path, exists = models[total - 1]
        orig_folder, guided_folder = _sweep_folders(root / spec.name, parameter, n_sweep, name,
                                                    held.key(path) if exists else None)
        rep.add(f"sweep of {n_sweep} {parameter} values", "original",
                n_sweep - (held.eval_rows(orig_folder) if orig_folder else 0), k_ms)
        rep.add(f"sweep from {name}'s predictions", "guided",
                n_sweep - (held.eval_rows(guided_folder) if guided_folder else 0))
        steps_out.append(rep)
    info = {"first_left": first_left, "N": N, "shard_size": cfg.gtl.shard_size, "execution": cfg.execution,
            "held_shards": held.shards(f"iter_{first_left:03d}/trajectories") if first_left is not None else 0,
            "problem": problem.name, "k": k_ms, "repair": ev.repair_iterations}
    return RunPlan(spec.name, header, steps_out, notes, info)


def _sweep_folders(run_dir: Path, parameter: str, n_sweep: int, last: str, key: str | None):
    """The evaluation folders `gtl report`'s default sweep solves into (originals, guided from the last
    model), named by orchestrator/report.py itself; (None, None) when the run does not exist yet."""
    from orchestrator import report
    from orchestrator.run import open_run
    from storage import RunDir

    if not RunDir(run_dir).exists():
        return None, None
    ctx = open_run(run_dir, show_progress=False, solves=False, create=False)
    _, sweep = report._sweep(ctx, parameter, n_sweep)
    prefix = report._set_prefix(ctx.rd, f"sweep_{parameter}_{n_sweep}", sweep, legacy=f"sweep_{parameter}")
    return f"{prefix}_originals", (f"{prefix}_guided_{last}_{key}" if key else None)


def plan_trainings(name: str, trainings: list[tuple[str, int]], header: str) -> RunPlan:
    step = Step(name, "training")
    for what, count in trainings:
        step.add(what, "train", count)
    return RunPlan(name, header, [step])


# ------------------------------------------------------------------------------------- the costs
def _recorded_shards(root: Path) -> dict[str, Path]:
    """sha256 -> path of every recorded trajectory shard of the runs in root (a copy adopted by another
    run is counted once)."""
    from storage import RunDir

    out = {}
    for manifest in sorted(root.glob("*/manifest.json")):
        rd = RunDir(manifest.parent)
        try:
            shards = rd.load()["shards"]
        except Exception:  # noqa: BLE001 - an unreadable manifest: that run's shards are not counted
            continue
        for rel, e in shards.items():
            if e.get("kind") == "trajectories" and e.get("sha256"):
                out.setdefault(e["sha256"], rd.root / rel)
    return out


_SHARD_CACHE: dict[str, tuple[str, str, list]] = {}  # sha256 -> (problem, [(kind, solve_time_s)])


def solve_kind(rho: float, repair_iterations: int, start: str) -> str:
    """The kind of a stored solve (SOLVE_KINDS) from its shard's metadata and its `start`."""
    if repair_iterations > 0:
        return "repair"
    if repair_iterations < 0:
        return "guided"  # the original NLP from the prediction (the rho0_warm control)
    if rho > 0:
        return {"warm_iterate": "iterate", "cold": "cold"}.get(start, "guided")
    return "original"


def measured_solves(root: Path) -> dict[str, dict]:
    """problem -> kind -> {'seconds': [...], 'shards': n} over the recorded trajectory shards of root."""
    from storage.parquet_shards import read_shard_columns

    out: dict[str, dict] = {}
    for sha, path in _recorded_shards(root).items():
        if sha not in _SHARD_CACHE:
            try:
                meta, _, table = read_shard_columns(path, ["solve_time_s", "start", "iterations"])
            except Exception:  # noqa: BLE001 - a file gone or corrupt since it was recorded: not counted
                continue
            starts = table.column("start").to_pylist()
            times = table.column("solve_time_s").to_pylist()
            _SHARD_CACHE[sha] = (meta.problem, [(solve_kind(meta.rho, meta.repair_iterations, s), float(t))
                                                for s, t in zip(starts, times) if t is not None and math.isfinite(t)])
        problem, rows = _SHARD_CACHE[sha]
        kinds = out.setdefault(problem, {})
        for kind in {k for k, _ in rows}:
            kinds.setdefault(kind, {"seconds": [], "shards": 0})["shards"] += 1
        for kind, t in rows:
            kinds[kind]["seconds"].append(t)
    return out


def measured_training(root: Path) -> tuple[float, int] | None:
    """(seconds per gradient step, trainings) over the training.json of the runs in root."""
    wall, steps, n = 0.0, 0, 0
    for path in root.glob("*/iter_*/training.json"):
        try:
            info = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if info.get("steps_run") and info.get("wall_time_s"):
            wall, steps, n = wall + float(info["wall_time_s"]), steps + int(info["steps_run"]), n + 1
    return (wall / steps, n) if steps else None


def costs(root: Path, problem: str, k: int, repair: int) -> dict[str, tuple[float, str]]:
    """kind -> (CPU seconds per solve, or per gradient step for 'train'; where the number comes from)."""
    found = measured_solves(root).get(problem, {}) if root.is_dir() else {}
    default = DEFAULT_COSTS.get(problem)
    out = {}
    for kind in (*SOLVE_KINDS, "train"):
        if kind == "train":
            m = measured_training(root) if root.is_dir() else None
            if m is not None:
                out[kind] = (m[0], f"measured: {m[1]} trainings' training.json in --root (wall s per step)")
                continue
        elif found.get(kind):
            sec = found[kind]["seconds"]
            out[kind] = (sum(sec) / len(sec), f"measured: mean of {len(sec)} solves in {found[kind]['shards']} "
                                              "shards in --root")
            continue
        if default is None:
            out[kind] = (math.nan, f"unknown: no shards of {problem!r} in --root and no default for it")
            continue
        value, source = default[kind]
        scale, why = 1.0, ""
        if kind == "original" and k != default["k"]:
            scale, why = k / default["k"], f", x {k}/{default['k']} starts"
        elif kind == "repair" and repair and repair != default["repair_k"]:
            scale, why = repair / default["repair_k"], f", x {repair}/{default['repair_k']} iterations"
        out[kind] = (value * scale, f"default: {source}{why}")
    return out


def workers_of(execution) -> tuple[int, str]:
    """How many solves run at once with this execution section, and why."""
    ex, n = execution.executor, execution.n_workers
    if ex == "serial":
        return 1, "serial executor"
    if ex == "slurm" and execution.options.get("cluster") == "local":
        return n, f"slurm with cluster: local (jobs as processes here): execution.workers {n}"
    if ex == "slurm":
        par = int(execution.options.get("array_parallelism", 256))
        if execution.options.get("pull"):
            return min(n, par), f"slurm pull mode: min(execution.workers {n}, array_parallelism {par}) elements"
        return par, f"slurm: array_parallelism {par} jobs at once (default 256)"
    return n, f"{ex} executor: execution.workers {execution.workers or f'0 = {n} cores here'}"


@dataclass
class Estimate:
    solve_s: float
    wall_solve_s: float  # each set's CPU over min(workers, its shards): a shard is solved by one worker
    train_s: float
    workers: int
    workers_why: str
    costs: dict
    totals: dict  # kind -> (solves or steps, starts)

    @property
    def wall_s(self) -> float:
        return self.wall_solve_s + self.train_s

    @property
    def cpu_s(self) -> float:
        return self.solve_s + self.train_s


def estimate(root: Path, plans: list[RunPlan]) -> Estimate:
    from gtl_pipeline.config import ExecutionConfig

    info = next((p.info for p in plans if p.info), {})
    c = costs(root, info.get("problem", "?"), info.get("k", 1), info.get("repair", 0))
    w, why = workers_of(info.get("execution") or ExecutionConfig())
    totals: dict[str, list] = {}
    solve_s = wall_s = 0.0
    for p in plans:
        size = int(p.info.get("shard_size") or 1)
        for st in p.steps:
            for item in st.items:
                t = totals.setdefault(item.kind, [0, 0])
                t[0] += item.count
                t[1] += item.count * item.starts
                if item.kind in SOLVE_KINDS:
                    cpu = item.count * c[item.kind][0]
                    solve_s += cpu
                    wall_s += cpu / max(1, min(w, math.ceil(item.count / item.sets / size)))
    train_s = totals.get("train", [0])[0] * c["train"][0]
    return Estimate(solve_s, wall_s, train_s, w, why, c, {k: tuple(v) for k, v in totals.items()})


def spent_solve_s(root: Path) -> float:
    """CPU seconds of every solve recorded in root so far (the shards' solve_time_s; copies once)."""
    if not root.is_dir():
        return 0.0
    return sum(sum(k["seconds"]) for kinds in measured_solves(root).values() for k in kinds.values())


def _h(seconds: float) -> str:
    return "?" if math.isnan(seconds) else f"{seconds / 3600:.3g}"


def _item_text(item: Item) -> str:
    if item.kind == "train":
        return f"{item.count} steps ({item.what})"
    starts = f" x {item.starts} starts" if item.kind == "original" and item.starts > 1 else ""
    return f"{item.count} {item.kind}{starts} ({item.what})"


def format_plan(title: str, plans: list[RunPlan], est: Estimate) -> str:
    lines = [f"PLAN {title} (what is left: finished iterations, recorded shards and existing checkpoints "
             "are subtracted)"]
    for p in plans:
        lines.append(f"  run {p.header}")
        lines += [f"    note: {n}" for n in p.notes]
        for st in p.steps:
            if st.items:
                text = "; ".join(_item_text(i) for i in st.items)
                lines += textwrap.wrap(text, 110, initial_indent=f"    {st.stage:<11} ",
                                       subsequent_indent=" " * 16)
        if not any(st.items for st in p.steps):
            lines.append("    nothing left")
    lines.append("  total left:")
    for kind in (*SOLVE_KINDS, "train"):
        if kind in est.totals:
            n, starts = est.totals[kind]
            extra = f" ({starts} starts)" if kind == "original" and starts != n else ""
            lines.append(f"    {KIND_TEXT[kind]:<46} {n}{extra}")
    lines.append(f"ESTIMATE: {_h(est.cpu_s)} CPU h ({_h(est.solve_s)} h solves + {_h(est.train_s)} h "
                 f"training); {_h(est.wall_s)} wall h on {est.workers} worker(s) "
                 f"({est.workers_why}; each solve set over min(workers, its shards of gtl.shard_size); training "
                 "runs between the solve stages, on the orchestrator; job start-up not counted)")
    lines.append("  CPU s per solve (per task for original solves) and per gradient step, from:")
    for kind in (*SOLVE_KINDS, "train"):
        value, source = est.costs[kind]
        lines.append(f"    {kind:<9} {value:.3g} s  {source}")
    return "\n".join(lines)


def sbatch_of_first(root: Path, plans: list[RunPlan]) -> str:
    """The sbatch script the slurm executor (submitit) submits for the first iteration left of the first
    run with one: orchestrator.executors.slurm.sbatch_script, with the array size the dispatcher asks for."""
    from orchestrator.executors.slurm import sbatch_script

    p = next((p for p in plans if p.info.get("first_left") is not None), None)
    if p is None:
        return "# no iteration left to submit (the evaluation's solve sets are submitted the same way, one array each)"
    info, execution = p.info, p.info["execution"]
    n_shards = math.ceil(info["N"] / info["shard_size"]) - info["held_shards"]
    n = n_shards
    if execution.options.get("pull"):  # one array of min(workers, array_parallelism, shards) pull elements
        n = max(1, min(execution.n_workers, int(execution.options.get("array_parallelism", 256)), n_shards))
    head = (f"# sbatch of {p.name}, iteration {info['first_left']}: {n_shards} shard(s) of {info['shard_size']} tasks, "
            f"one array of {n} element(s) (orchestrator.executors.slurm.sbatch_script)")
    return head + "\n" + sbatch_script({**execution.options, "run_dir": root / p.name}, n)


def check_execution_here(plans: list[RunPlan], dry_run: bool) -> str | None:
    """The executor's checks (registry, options) before anything runs. A dry run on a machine without
    Slurm checks what does not depend on the machine and returns a note instead of failing."""
    import shutil

    from orchestrator.executors.base import check_execution, get_backend

    execution = next((p.info["execution"] for p in plans if p.info), None)
    if execution is None:
        return None
    try:
        check_execution(execution)
    except Exception as exc:
        if not (dry_run and execution.executor == "slurm" and shutil.which("sbatch") is None):
            raise
        options = {k: v for k, v in execution.options.items() if k != "pull"}
        get_backend("slurm").check_options({**options, "cluster": "local"})  # the options themselves
        return f"note: {exc} (a dry run goes on: the plan and script are what a machine with Slurm would run)"
    return None


# ---------------------------------------------------------------------------------- the campaign
class Campaign:
    """The runs of one experiment: planned before anything starts, then run with a progress line
    after each run's iterations and each evaluation (the plan re-made from the root each time)."""

    def __init__(self, title: str, root: Path, specs: list[RunSpec], reports: dict[str, int] | None = None,
                 trainings=None):
        self.title, self.root, self.specs = title, root, specs
        self.reports = reports or {}  # run name -> n_sweep: the first run of a table2 report
        self.trainings = trainings or (lambda: [])  # () -> [RunPlan]: the trainings left (re-planned each time)
        self.n_runs = len(specs) + len(self.trainings())
        self.runs_done = 0

    def plans(self) -> list[RunPlan]:
        out = []
        for spec in self.specs:  # the runs before this one are evaluated by the time it is
            out.append(plan_run(self.root, spec, {s.name for s in self.specs[:len(out)]}, self.reports.get(spec.name)))
        return out + self.trainings()

    def start(self, dry_run: bool) -> None:
        plans = self.plans()
        note = check_execution_here(plans, dry_run)
        est = estimate(self.root, plans)
        self.total_solve_s = spent_solve_s(self.root) + est.solve_s
        print(format_plan(self.title, plans, est), flush=True)
        if note:
            print(note, flush=True)
        execution = next((p.info["execution"] for p in plans if p.info), None)
        if dry_run and execution is not None and execution.executor == "slurm":
            print(sbatch_of_first(self.root, plans), flush=True)

    def progress(self, what: str) -> None:
        est = estimate(self.root, self.plans())
        spent = spent_solve_s(self.root)
        print(f"progress: {self.runs_done}/{self.n_runs} runs done ({what}); solves {_h(spent)} CPU h so far of "
              f"~{_h(self.total_solve_s)} estimated at the start; left ~{_h(est.cpu_s)} CPU h "
              f"(~{_h(est.wall_s)} wall h on {est.workers} worker(s))", flush=True)

    def run(self, spec: RunSpec) -> dict:
        """The spec's iterations, then its evaluation (what is missing of both)."""
        from orchestrator.evaluation import evaluate_run
        from orchestrator.iteration import run
        from orchestrator.run import open_run
        from storage import RunDir

        run_dir = self.root / spec.name
        rd = RunDir(run_dir)
        cfg, _, _ = _parsed(spec, self.root)
        done, total = _iterations_of(rd, spec.iterations, cfg.gtl.max_iterations)
        t0 = time.perf_counter()
        if len(done) < total:
            cfg_path = _write_config(self.root, spec) if not done else None
            run(run_dir, cfg_path, total - len(done), show_progress=False, execution=EXECUTION or None)
        print(f"  {spec.name}: {len(done)} -> {total} iterations, {time.perf_counter() - t0:.0f} s", flush=True)
        self.progress(f"{spec.name}: iterations")
        ctx = open_run(run_dir, show_progress=False, execution=EXECUTION or None, create=False)
        source = _originals_source(self.root, spec) if spec.share_from else None
        res = evaluate_run(ctx, control=spec.control, show_progress=False, split=spec.split, originals_from=source)
        self.runs_done += 1
        self.progress(f"{spec.name}: evaluation")
        return res

    def report(self, names: list[str], out: Path, n_sweep: int) -> Path:
        from orchestrator.report import write_report
        from orchestrator.run import open_run

        first = open_run(self.root / names[0], show_progress=False, execution=EXECUTION or None, create=False)
        md = write_report([first, *[self.root / n for n in names[1:]]], out, n_sweep=n_sweep, show_progress=False)
        self.progress(f"report {out.name}")
        return md


def _rows(res: dict, vs: str) -> dict:
    return {r["model"]: r for r in res["rows"] if r["vs"] == vs}


def _table2_specs(a, base) -> tuple[list[RunSpec], dict]:
    specs, groups = [], {}
    share = tuple(f"gtl0_N{a.n}_rho{a.rho:g}_seed{s}" for s in a.seeds)
    # and the finished evaluations of other seeds in the root (a campaign split over several
    # invocations or machines: `--seeds 2` alone beside an earlier `--seeds 0 1`)
    share += tuple(sorted(p.name for p in Path(a.root).glob(f"gtl0_N{a.n}_rho{a.rho:g}_seed*")
                          if p.name not in share and (p / "evaluation" / "results.json").is_file()))
    for method, extra in (("gtl0", {}), ("gtl", {"alpha": a.alpha})):
        if method not in a.methods:
            continue
        for seed in a.seeds:
            name = f"{method}_N{a.n}_rho{a.rho:g}_seed{seed}"
            cfg = _config_dict(base, gtl={"method": method, "n_tasks": a.n, "rho": a.rho, "seed": seed,
                                          "max_iterations": a.iterations, **extra}, training={"seed": seed})
            # Every run has the same problem and test split: the test tasks' optima are solved once,
            # by the first run evaluated, and copied by the others (adopt_originals checks the tasks).
            specs.append(RunSpec(name, cfg, a.iterations, control=method in a.control_for, share_from=share))
            groups.setdefault(f"report_{method}_N{a.n}", []).append(name)
    return specs, groups


def table2(a, base):
    root = Path(a.root)
    specs, groups = _table2_specs(a, base)
    camp = Campaign("table2", root, specs, {names[0]: a.sweep for names in groups.values()})
    camp.start(a.dry_run)
    if a.dry_run:
        return
    by_name = {s.name: s for s in specs}
    for folder, names in groups.items():
        for name in names:
            camp.run(by_name[name])
        md = camp.report(names, root / folder, a.sweep)
        print(f"{names[0].split('_')[0]}: {md}")
        print(md.read_text().split("## Table II analogue", 1)[1].split("## Figures", 1)[0])


def _gtl0_spec(a, base, n: int, rho: float, **kw) -> RunSpec:
    seed = a.seeds[0]
    cfg = _config_dict(base, gtl={"method": "gtl0", "n_tasks": n, "rho": rho, "seed": seed, "max_iterations": 2},
                       training={"seed": seed})
    return RunSpec(f"gtl0_N{n}_rho{rho:g}_seed{seed}", cfg, 2, **kw)


def rho_sweep(a, base):
    from storage import RunDir

    root = Path(a.root)
    specs = [_gtl0_spec(a, base, a.n, rho, split="validation", control=False) for rho in a.rhos]
    camp = Campaign("rho-sweep", root, specs)
    camp.start(a.dry_run)
    if a.dry_run:
        return
    print("rho | median rho*D/(J/J0) | guided cost / optimal | W^1 vs guided: median | vs original: median | "
          "> 0.01 (guided)")
    for rho, spec in zip(a.rhos, specs):
        res = camp.run(spec)
        guidance = RunDir(root / spec.name).load()["iterations"]["1"].get("guidance", {})
        g, o = _rows(res, "guided")["gtl0_iter1"], _rows(res, "original")["gtl0_iter1"]
        print(f"{rho:g} | {guidance.get('median_rho_D_over_J', float('nan')):.3g} | "
              f"{g.get('guided_cost_over_optimal_median', float('nan')):.4g} | {g['median']:.4g} | {o['median']:.4g} | "
              f"{100 * g.get('frac_above_0.01', float('nan')):.1f}%", flush=True)


def learning_curve(a, base):
    root = Path(a.root)
    specs = [_gtl0_spec(a, base, n, a.rho) for n in a.ns]
    camp = Campaign("learning-curve", root, specs)
    camp.start(a.dry_run)
    if a.dry_run:
        return
    print("N | Regression W^0 vs original: median / mean | GTL-0 W^1 vs guided: median / mean | control vs guided")
    for n, spec in zip(a.ns, specs):
        res = camp.run(spec)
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


def _existing_run(root: Path, name: str, why: str):
    """(RunDir, stored RunConfig) of a run the experiment reads (CampaignError when there is none)."""
    from gtl_pipeline.config import parse_config
    from orchestrator.run import with_execution
    from storage import RunDir

    rd = RunDir(root / name)
    if not rd.exists():
        raise CampaignError(f"{rd.root}: no run there ({why})")
    return rd, with_execution(parse_config(rd.config(), str(rd.config_file)), EXECUTION or None)


def _trainings_info(cfg) -> dict:
    return {"problem": cfg.problem.get("name", "?"), "execution": cfg.execution, "k": 1, "repair": 0}


def _converged_rows(held: _Held, folder: str) -> int:
    """Converged solves (storage CONVERGED outcomes) in the recorded trajectory shards of a run's folder."""
    from storage.batches import CONVERGED
    from storage.parquet_shards import read_shard_columns

    prefix = folder.rstrip("/") + "/"
    n = 0
    for rel, e in held.manifest["shards"].items():
        if e.get("kind") == "trajectories" and rel.startswith(prefix) and "/" not in rel[len(prefix):]:
            outcomes = read_shard_columns(held.rd.root / rel, ["outcome"])[2].column("outcome").to_pylist()
            n += sum(o in CONVERGED for o in outcomes)
    return n


def _curve_runs(a) -> list[str]:
    """The runs whose original optima regression-curve trains on, in order (the first N are nested):
    the first --seeds' run, or with --pool-seeds the runs of those solve seeds (their tasks differ)."""
    return [f"gtl0_N{a.n}_rho{a.rho:g}_seed{s}" for s in (a.pool_seeds or a.seeds[:1])]


def _curve_dir(a) -> Path:
    return Path(a.root) / ("regression_curve" if not a.pool_seeds else
                           "regression_curve_pool" + "_".join(map(str, a.pool_seeds))
                           + (f"_steps{a.fixed_steps}" if a.fixed_steps else ""))


def _curve_steps(a, cfg, n: int) -> int:
    """Training steps at N: the same epochs as the run's (steps proportional to N), or --fixed-steps
    at every N (equal training)."""
    return int(a.fixed_steps) if a.fixed_steps else int(round(cfg.training.steps * n / a.n))


def regression_curve_plan(a) -> RunPlan:
    """The trainings regression-curve makes: per N of --ns (up to the optima the run holds) and seed."""
    names = _curve_runs(a)
    available, cfg = 0, None
    for name in names:
        rd, c = _existing_run(Path(a.root), name, "regression-curve reads a table2 GTL-0 run: run table2 first")
        cfg = cfg or c
        held = _Held(rd)
        available += _converged_rows(held, "iter_000/trajectories") + sum(
            _converged_rows(held, f"evaluation/control_originals_iter_{k:03d}/trajectories")
            for k in range(1, a.iterations))
    trainings, skipped = [], []
    for n in a.ns:
        if n > available:
            skipped.append(n)
            continue
        trainings += [(f"N {n} seed {seed}", _curve_steps(a, cfg, n)) for seed in a.seeds
                      if not (_curve_dir(a) / f"N{n}_seed{seed}.pt").exists()]
    plan = plan_trainings(f"regression_curve (from {', '.join(names)})", trainings,
                          f"regression_curve: Regression at N = {a.ns} from {', '.join(names)}'s {available} original "
                          f"optima, seeds {a.seeds} (no solves)")
    plan.notes += [f"N {n}: only {available} optima, skipped" for n in skipped]
    plan.info = _trainings_info(cfg)
    return plan


def training_seeds_plans(a) -> list[RunPlan]:
    """The retrainings training-seeds makes: every finished W^k of each run, per other training seed."""
    from orchestrator.evaluation import EV

    plans = []
    for method_name in a.methods:
        name = f"{method_name}_N{a.n}_rho{a.rho:g}_seed{a.seeds[0]}"
        rd, cfg = _existing_run(Path(a.root), name, "training-seeds retrains a finished run: run table2 first")
        held = _Held(rd)
        done = rd.completed_iterations()
        trainings = []
        evaluated = bool(rd.evaluation_shards("originals", "trajectories", EV).recorded())
        if evaluated:
            out_dir = Path(a.root) / "training_seeds" / name
            trainings = [(f"W^{k} seed {seed}", _steps_per_training(cfg, cfg.gtl.n_tasks)) for k in done
                         for seed in a.train_seeds if seed != cfg.training.seed
                         and not (out_dir / f"W{k}_seed{seed}.pt").exists()]
        plan = plan_trainings(name, trainings, f"{name}: W^{done} retrained with training seeds {a.train_seeds} "
                                               "(no solves)")
        if not evaluated:
            plan.notes.append("no test originals (evaluate it first): skipped")
        plan.info = _trainings_info(cfg)
        plans.append(plan)
    return plans


def regression_curve(a, base):
    import numpy as np

    from orchestrator.evaluation import EV
    from orchestrator.run import open_run
    from orchestrator.train import fit_network, fit_targets

    camp = Campaign("regression-curve", Path(a.root), [], trainings=lambda: [regression_curve_plan(a)])
    camp.start(a.dry_run)
    if a.dry_run:
        return
    parts, ctx, test = [], None, None
    for name in _curve_runs(a):
        c = open_run(Path(a.root) / name, show_progress=False, execution=EXECUTION or None, create=False)
        ctx = ctx or c
        parts.append(c.rd.shards_of(0, "trajectories").read_trajectories())
        for k in range(1, a.iterations):
            folder = c.rd.evaluation_shards(f"control_originals_iter_{k:03d}", "trajectories", EV)
            if folder.recorded():
                parts.append(folder.read_trajectories())
        o = _test_originals(c)[0]
        if test is not None and not (np.array_equal(o.task_id, test.task_id) and np.allclose(o.tau, test.tau)):
            raise CampaignError(f"{name}: its test tasks are not the first run's: the pooled runs must share them")
        test = o
    cfg = ctx.cfg
    tau, X, T, _ = fit_targets(parts)  # in run, then iteration order: the first N are nested
    orig, ok, ch = _test_originals(ctx)
    out_dir = _curve_dir(a)
    out_dir.mkdir(exist_ok=True)
    rows = []
    print(f"{', '.join(_curve_runs(a))}: {len(tau)} original optima; test tasks {int(ok.sum())}")
    print("N | seed | steps | mean | median | p95 | > 0.01 | > 0.015", flush=True)
    for n in a.ns:
        if n > len(tau):
            print(f"{n}: only {len(tau)} optima, skipped")
            continue
        steps = _curve_steps(a, cfg, n)
        for seed in a.seeds:
            path = out_dir / f"N{n}_seed{seed}.pt"
            if not path.exists():
                import dataclasses

                training = dataclasses.replace(cfg.training, steps=steps, seed=seed)
                fit_network(ctx, tau[:n], X[:n], T[:n], path,
                            lambda r, n=n, steps=steps, seed=seed: {"n_tasks": n, "steps": steps, "seed": seed,
                                                                    "best_step": int(r.best_step)},
                            training=training, threads=a.threads)
            s = _score(path, orig, ok, ch)
            from gtl_pipeline.training import load_checkpoint

            best = load_checkpoint(path)[1].get("best_step")  # where the validation chose the weights
            # the error summary's own "n" is the test task count: kept as n_test, n is the training N
            rows.append({**s, "n_test": s.get("n"), "n": n, "seed": seed, "steps": steps, "best_step": best})
            print(f"{n} | {seed} | {steps} (best at {best}) | {_scores_line(s)}", flush=True)
    (out_dir / "results.json").write_text(json.dumps(rows, indent=1))
    camp.runs_done = 1
    camp.progress("regression_curve")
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

    camp = Campaign("training-seeds", Path(a.root), [], trainings=lambda: training_seeds_plans(a))
    camp.start(a.dry_run)
    if a.dry_run:
        return
    torch.set_num_threads(a.threads)
    out = {}
    print("run | model | training seed | mean | median | p95 | > 0.01 | > 0.015 (vs original)", flush=True)
    for method_name in a.methods:
        run_dir = Path(a.root) / f"{method_name}_N{a.n}_rho{a.rho:g}_seed{a.seeds[0]}"
        ctx = open_run(run_dir, show_progress=False, execution=EXECUTION or None, create=False)
        method = ctx.method
        camp.runs_done += 1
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
        camp.progress(run_dir.name)
    (Path(a.root) / "training_seeds" / "results.json").write_text(json.dumps(out, indent=1))


def _prepare(a) -> dict:
    """Check the input (CampaignError: one line, exit 2), fill OVERRIDES and EXECUTION, load the base config."""
    from gtl_pipeline.config import SECTIONS

    OVERRIDES.clear()
    EXECUTION.clear()
    root = Path(a.root)
    if root.exists() and not root.is_dir():
        raise CampaignError(f"--root {root}: is a file, not a folder of runs")
    if a.sweep != 0 and not 3 <= a.sweep <= 2000:
        raise CampaignError(f"--sweep {a.sweep}: 0 (no continuity sweep) or 3 to 2000 values")
    for flag, values in (("--n", [a.n]), ("--ns", a.ns)):
        bad = [n for n in values if n < 2]
        if bad:
            raise CampaignError(f"{flag} {bad[0]}: N must be at least 2 (a training needs a training and a "
                                "validation solve)")
    for item in a.set:
        key, eq, value = item.partition("=")
        section, dot, name = key.partition(".")
        if not (eq and dot and section and name):
            raise CampaignError(f"--set {item}: expected SECTION.KEY=VALUE, e.g. training.steps=10000")
        if section not in SECTIONS:
            raise CampaignError(f"--set {item}: unknown config section {section!r} (allowed: {', '.join(SECTIONS)})")
        try:
            OVERRIDES.setdefault(section, {})[name] = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            raise CampaignError(f"--set {item}: the value is not YAML ({str(exc).splitlines()[0]})") from None
    EXECUTION.update(OVERRIDES.get("execution", {}))
    if a.executor is not None:
        EXECUTION["executor"] = a.executor
    if a.workers is not None:
        EXECUTION["workers"] = a.workers
    path = Path(a.config)
    if not path.is_file():
        raise CampaignError(f"--config {path}: no such file")
    try:
        base = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise CampaignError(f"--config {path}: not a valid YAML config ({str(exc).splitlines()[0]})") from None
    if not isinstance(base, dict):
        raise CampaignError(f"--config {path}: expected a mapping at the top")
    return base


def main(argv=None):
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
    ap.add_argument("--sweep", type=int, default=101,
                    help="values of the report's continuity sweep (table2); 0: none (no sweep solves)")
    ap.add_argument("--threads", type=int, default=2, help="regression-curve, training-seeds: torch threads")
    ap.add_argument("--pool-seeds", type=int, nargs="+", default=None,
                    help="regression-curve: pool the original optima of these solve seeds' runs (in this order; "
                         "they must share the test tasks), instead of the first --seeds' run alone")
    ap.add_argument("--fixed-steps", type=int, default=None,
                    help="regression-curve: this many training steps at every N (equal training) instead of "
                         "steps proportional to N (equal epochs)")
    ap.add_argument("--methods", nargs="+", default=["gtl0", "gtl"], choices=["gtl0", "gtl"],
                    help="table2: the methods run; training-seeds: the runs (of --n, --rho, first --seeds) to retrain")
    ap.add_argument("--train-seeds", type=int, nargs="+", default=[0, 1, 2], help="training-seeds: training seeds")
    ap.add_argument("--control-for", nargs="+", default=["gtl0", "gtl"], choices=["gtl0", "gtl"],
                    help="table2: methods whose runs train and evaluate the equal-data Regression control "
                         "(with the same N, seed and iterations the control is the same for both)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a config value in every run (YAML value), e.g. --set training.steps=10000")
    ap.add_argument("--executor", default=None,
                    help="where every run of this invocation executes (execution.executor: local, slurm, dask, ...); "
                         "not part of the runs' meaning")
    ap.add_argument("--workers", type=int, default=None, help="execution.workers for this invocation")
    ap.add_argument("--dry-run", action="store_true",
                    help="print the plan and the estimate (and, with the slurm executor, the sbatch script of the "
                         "first iteration left) and exit without solving or writing anything")
    a = ap.parse_args(argv)
    from gtl_pipeline.checks import ConfigError
    from orchestrator.errors import StageError
    from storage import RunDirError

    try:
        base = _prepare(a)
        {"table2": table2, "rho-sweep": rho_sweep, "learning-curve": learning_curve,
         "regression-curve": regression_curve, "training-seeds": training_seeds}[a.experiment](a, base)
    except (CampaignError, ConfigError, RunDirError, StageError) as exc:
        print(f"experiments.py {a.experiment}: {exc}", file=sys.stderr, flush=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
