"""benchmarks/experiments.py as a campaign tool: the plan and CPU-hour estimate it prints before
anything starts, what a resumed campaign has left, the estimate from measured shards, --dry-run,
the slurm dry run's sbatch script and bad input. Counts are derived here from the config, and
checked against what a real (tiny, swing-up) campaign recorded in its shards."""
from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
from collections import Counter, defaultdict
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from tests.conftest import ROOT

SCRIPT = ROOT / "benchmarks" / "experiments.py"
_spec = importlib.util.spec_from_file_location("experiments_under_test", SCRIPT)
experiments = sys.modules.setdefault("experiments_under_test", importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(experiments)

# a swing-up campaign that really runs in seconds: N 4 in shards of 2, 20 gradient steps, 4 test tasks
N, ITERATIONS, N_TEST, SWEEP, STEPS, SHARD = 4, 2, 4, 3, 20, 2
TINY = ["--config", "configs/swingup.yaml", "--n", str(N), "--iterations", str(ITERATIONS), "--methods", "gtl0",
        "--sweep", str(SWEEP), "--set", f"gtl.shard_size={SHARD}", "--set", f"training.steps={STEPS}",
        "--set", "training.warmup_steps=0", "--set", "training.eval_every=10", "--set", f"evaluation.n_tasks={N_TEST}",
        "--set", "evaluation.n_boot=100", "--set", "network.hidden_size=16", "--set", "execution.workers=1"]
REPAIR = 5  # evaluation.repair_iterations: the config's default (configs/swingup.yaml does not set it)


def _experiments(*args, check: bool = True, timeout: float = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], cwd=ROOT, capture_output=True, text=True,
                          env=env, timeout=timeout)
    if check:
        assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def _totals(out: str) -> dict[str, tuple[int, int]]:
    """kind -> (solves or steps, starts) from the plan's 'total left:' block."""
    block = out.split("  total left:\n", 1)[1].split("ESTIMATE:", 1)[0]
    by_text = {text: kind for kind, text in experiments.KIND_TEXT.items()}
    found = {}
    for line in block.splitlines():
        m = re.match(r"^    (.+?)\s{2,}(\d+)(?: \((\d+) starts\))?$", line)
        assert m, line
        n = int(m.group(2))
        found[by_text[m.group(1)]] = (n, int(m.group(3) or n))
    return found


def _tree(root: Path) -> dict[str, str]:
    """Every file under root and its sha256: what a dry run must leave as it was."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


# ------------------------------------------------------------------------------ a fresh root
def test_fresh_root_plan_counts_what_the_config_implies(tmp_path):
    n, it, n_test, sweep, steps = 6, 3, 5, 7, 50
    root = tmp_path / "fresh"
    out = _experiments("table2", "--config", "configs/swingup.yaml", "--root", root, "--n", n, "--iterations", it,
                       "--seeds", 0, 1, "--sweep", sweep, "--set", f"training.steps={steps}",
                       "--set", f"evaluation.n_tasks={n_test}", "--dry-run").stdout
    assert not root.exists(), "a dry run writes nothing"
    runs = [f"{m}_N{n}_rho1_seed{s}" for m in ("gtl0", "gtl") for s in (0, 1)]
    for name in runs:
        seed = name[-1]
        assert f"run {name}: method {name.split('_')[0]}, N {n}, iterations 0/{it} done, seed {seed} " in out
    # derived from the config: per run, iteration 0 original, iterations 1.. guided (full GTL: from the
    # previous iterate); the evaluation: the test originals once (the other runs copy them), the
    # equal-data control's originals of iterations 1..it-1, per model (it iterations + control) a guided
    # and a repair set, the last model's two controls; full GTL's validation tasks; one sweep per method.
    models = it + 1
    expect = {
        "original": 4 * n + 4 * (it - 1) * n + n_test + 2 * n_test + 2 * sweep,
        "guided": 2 * (it - 1) * n + 4 * models * n_test + 4 * n_test + 2 * sweep,
        "iterate": 2 * (it - 1) * n,
        "cold": 4 * n_test,
        "repair": 4 * models * n_test,
        "train": 4 * (it * steps + it * steps),  # W^0..W^{it-1}, and the control: as many steps as W^{it-1}'s chain
    }
    assert {k: v[0] for k, v in _totals(out).items()} == expect
    assert out.count("test originals copied from gtl0_N6_rho1_seed0") == 3
    # the estimate: swing-up defaults (no shards in the root), in CPU and wall hours
    assert "original  0.031 s  default:" in out
    cpu_s = sum(expect[k] * experiments.DEFAULT_COSTS["swingup"][k][0] for k in expect)
    assert re.search(rf"ESTIMATE: {cpu_s / 3600:.3g} CPU h", out), out.split("ESTIMATE:")[1][:200]


def test_walking_plan_multiplies_original_solves_by_the_multistart_k(tmp_path):
    out = _experiments("table2", "--config", "configs/talos_walk.yaml", "--root", tmp_path / "walk", "--n", 5000,
                       "--iterations", 3, "--seeds", 0, 1, 2, "--dry-run").stdout
    tot = _totals(out)
    n_test, sweep = 50, 101  # configs/talos_walk.yaml evaluation.n_tasks, the default --sweep
    originals = 6 * 5000 + 6 * 2 * 5000 + n_test + 3 * n_test + 2 * sweep
    assert tot["original"] == (originals, 3 * originals)  # multistart {k: 3}
    assert "5000 original x 3 starts (iter 0)" in out
    assert "original  7 s  default: mean ~7 CPU s per task with multistart k = 3" in out


# --------------------------------------------------------------------- a campaign that ran
def _kind_of_folder(rel: str) -> str:
    """The kind of a solve from where experiments.py's runs put it (not from the shard's metadata)."""
    parts = rel.split("/")
    if parts[0] == "iter_000":
        return "original"
    if parts[0].startswith("iter_"):
        return "guided"
    name = parts[1]
    if name.startswith("repair"):
        return "repair"
    if name.startswith("control_guided_cold_"):
        return "cold"
    if name.endswith("_originals") or name.startswith("control_originals_") or name == "originals":
        return "original"
    assert name.startswith(("guided_", "control_rho0_warm_")) or "_guided_" in name, name
    return "guided"


def _recorded_solves(root: Path) -> dict[str, list[float]]:
    """kind -> solve_time_s of every solve recorded in the runs' manifests, read here with pyarrow."""
    out = defaultdict(list)
    for manifest in root.glob("*/manifest.json"):
        for rel, entry in json.loads(manifest.read_text())["shards"].items():
            if entry["kind"] == "trajectories":
                col = pq.read_table(manifest.parent / rel, columns=["solve_time_s"]).column("solve_time_s")
                out[_kind_of_folder(rel)] += col.to_pylist()
    return out


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """A tiny table2 campaign: its plan before, then the real run's output (one GTL-0 run, one seed)."""
    root = tmp_path_factory.mktemp("campaign") / "root"
    before = _experiments("table2", "--root", root, "--seeds", 0, *TINY, "--dry-run").stdout
    ran = _experiments("table2", "--root", root, "--seeds", 0, *TINY)
    return root, before, ran.stdout


@pytest.mark.slow
def test_the_plan_is_what_the_campaign_solved_and_trained(campaign):
    root, before, ran = campaign
    planned = _totals(before)
    solved = _recorded_solves(root)
    assert {k: v[0] for k, v in planned.items() if k != "train"} == {k: len(v) for k, v in solved.items()}
    # the trainings: W^0, W^1 (training.json) and the equal-data control (as many steps as W^1's chain)
    run = root / f"gtl0_N{N}_rho1_seed0"
    trained = sum(json.loads(p.read_text())["steps_run"] for p in run.glob("iter_*/training.json"))
    assert planned["train"][0] == 2 * trained == 2 * ITERATIONS * STEPS
    assert (run / "evaluation" / f"control_regression_upto_001_steps{ITERATIONS * STEPS}.pt").is_file()
    # progress: after the run's iterations, its evaluation and the report, with the CPU spent from the shards
    lines = [ln for ln in ran.splitlines() if ln.startswith("progress:")]
    assert len(lines) == 3 and "0/1 runs done" in lines[0] and all("1/1 runs done" in ln for ln in lines[1:])
    spent_h = sum(map(sum, solved.values())) / 3600
    assert re.search(rf"solves {spent_h:.3g} CPU h so far", lines[-1]), (lines[-1], spent_h)
    assert "left ~0 CPU h" in lines[-1]


@pytest.mark.slow
def test_a_finished_root_plans_nothing_and_estimates_from_its_shards(campaign):
    root, _, _ = campaign
    tree = _tree(root)
    out = _experiments("table2", "--root", root, "--seeds", 0, *TINY, "--dry-run").stdout
    assert _tree(root) == tree, "a dry run changes nothing in the root"
    assert f"gtl0_N{N}_rho1_seed0: method gtl0, N {N}, iterations {ITERATIONS}/{ITERATIONS} done" in out
    assert "nothing left" in out and "ESTIMATE: 0 CPU h" in out
    # the per-solve costs now come from the shards: means computed here from the Parquet columns
    solved = _recorded_solves(root)
    shards = Counter(_kind_of_folder(rel) for m in root.glob("*/manifest.json")
                     for rel, e in json.loads(m.read_text())["shards"].items() if e["kind"] == "trajectories")
    for kind, times in solved.items():
        mean = sum(times) / len(times)
        assert re.search(rf"    {kind} +{mean:.3g} s  measured: mean of {len(times)} solves in {shards[kind]} shards",
                         out), (kind, mean, out.split("CPU s per solve")[1])
    assert "iterate   0.031 s  default:" in out  # no full GTL shard in this root: the default stays
    assert re.search(r"train +[\d.e-]+ s  measured: 2 trainings' training.json", out)


@pytest.mark.slow
def test_a_resumed_campaign_plans_only_what_is_left(campaign):
    root, _, _ = campaign
    out = _experiments("table2", "--root", root, "--seeds", 0, 1, *TINY, "--dry-run").stdout
    assert f"gtl0_N{N}_rho1_seed0: method gtl0, N {N}, iterations {ITERATIONS}/{ITERATIONS} done" in out
    assert f"gtl0_N{N}_rho1_seed1: method gtl0, N {N}, iterations 0/{ITERATIONS} done, seed 1" in out
    assert "test originals copied from gtl0_N4_rho1_seed0" in out
    models = ITERATIONS + 1
    expect = {"original": N + (ITERATIONS - 1) * N,  # iteration 0 and the control's; the test originals are copied
              "guided": (ITERATIONS - 1) * N + models * N_TEST + N_TEST, "cold": N_TEST, "repair": models * N_TEST,
              "train": 2 * ITERATIONS * STEPS}  # the report's sweep is the first run's: solved already
    assert {k: v[0] for k, v in _totals(out).items()} == expect
    # seed 1 on its own (another invocation, another machine): the finished seed 0 still shares its optima
    alone = _experiments("table2", "--root", root, "--seeds", 1, *TINY, "--dry-run").stdout
    assert "test originals copied from gtl0_N4_rho1_seed0" in alone


@pytest.mark.slow
def test_regression_curve_rows_carry_the_training_n_and_the_trend(campaign):
    """regression-curve on the campaign's optima (iteration 0 + the control's): one row per N and
    training seed whose `n` is the training N (the error summary's own task count is `n_test`), the
    trend over N printed and drawn; --pool-seeds with --fixed-steps trains every N for those steps."""
    root, _, _ = campaign
    common = ["regression-curve", "--root", root, "--config", "configs/swingup.yaml", "--n", N,
              "--iterations", ITERATIONS, "--seeds", 0, "--threads", 1]
    out = _experiments(*common, "--ns", 2, 4).stdout
    rows = json.loads((root / "regression_curve" / "results.json").read_text())
    assert sorted(r["n"] for r in rows) == [2, 4] and {r["n_test"] for r in rows} <= set(range(1, N_TEST + 1))
    assert [r["steps"] for r in sorted(rows, key=lambda r: r["n"])] == [STEPS // 2, STEPS]  # equal epochs
    assert "trend over N = [2, 4]" in out and (root / "regression_curve" / "regression_curve.png").is_file()
    _experiments(*common, "--ns", 4, "--pool-seeds", 0, "--fixed-steps", 10)
    pooled = json.loads((root / "regression_curve_pool0_steps10" / "results.json").read_text())
    assert [(r["n"], r["steps"]) for r in pooled] == [(4, 10)] and isinstance(pooled[0]["best_step"], int)


# ------------------------------------------------------------------------------ the slurm dry run
@pytest.mark.parametrize("pull", [False, True])
def test_slurm_dry_run_prints_the_sbatch_script_submitit_submits(tmp_path, pull):
    root = tmp_path / "cluster"
    options = {"partition": "cpu", "time": 30, "mem": "4G", "array_parallelism": 64,
               "setup": ["source /opt/venv/bin/activate"], **({"pull": True} if pull else {})}
    out = _experiments("table2", "--config", "configs/talos_walk.yaml", "--root", root, "--n", 500, "--seeds", 0,
                       "--methods", "gtl0", "--executor", "slurm", "--workers", 8,
                       "--set", f"execution.options={json.dumps(options)}", "--dry-run").stdout
    assert not root.exists()
    script = out.split("#!/bin/bash", 1)[1]
    sbatch = sorted(ln for ln in script.splitlines() if ln.startswith("#SBATCH"))
    logs = root / "gtl0_N500_rho1_seed0" / "slurm_logs"
    elements = 8 if pull else 500 // 25  # pull: min(workers, array_parallelism, shards); else one job per shard
    assert sbatch == sorted([
        f"#SBATCH --array=0-{elements - 1}%{min(64, elements)}", "#SBATCH --cpus-per-task=1",
        f"#SBATCH --error={logs}/%A_%a_0_log.err", "#SBATCH --job-name=gtl", "#SBATCH --mem=4G",
        "#SBATCH --nodes=1", "#SBATCH --ntasks-per-node=1", "#SBATCH --open-mode=append",
        f"#SBATCH --output={logs}/%A_%a_0_log.out", "#SBATCH --partition=cpu", "#SBATCH --signal=USR2@90",
        "#SBATCH --time=30", "#SBATCH --wckey=submitit"])
    assert "export OMP_NUM_THREADS=1\n" in script and "source /opt/venv/bin/activate\n" in script
    assert f"-m submitit.core._submit {logs}" in script
    assert f"iteration 0: 20 shard(s) of 25 tasks, one array of {elements} element(s)" in out
    # what the slurm workers run at once: the wall estimate's workers
    assert f"on {8 if pull else 64} worker(s) (slurm" in out
    if shutil.which("sbatch") is None:
        assert "note: execution.options.cluster: no Slurm on this machine" in out


# ------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("args, says", [
    (["--set", "trainig.steps=10"], "--set trainig.steps=10: unknown config section 'trainig'"),
    (["--set", "training.steps"], "--set training.steps: expected SECTION.KEY=VALUE"),
    (["--n", "1"], "--n 1: N must be at least 2"),
    (["--sweep", "2"], "--sweep 2: 0 (no continuity sweep) or 3 to 2000 values"),
    (["--set", "gtl.shard_size=0"], "gtl.shard_size"),
    (["--executor", "nosuch"], "execution.executor"),
    ("FILE", "is a file, not a folder of runs"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, says):
    root = tmp_path / "runs"
    if args == "FILE":
        root.write_text("not a folder")
        args = []
    proc = _experiments("table2", "--root", root, "--n", 10, *args, check=False, timeout=120)  # refused at once
    assert proc.returncode == 2, (proc.returncode, proc.stdout[-500:], proc.stderr[-2000:])
    assert len(proc.stderr.strip().splitlines()) == 1 and says in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr and not proc.stdout
    assert root.is_file() or not root.exists()
