"""The online planner (gtl_pipeline/planner.py) and `gtl plan`, on the small swing-up problem.

One run directory is made once for the module, without the pipeline: 6 original solves set the
normalisation of two tiny seeded networks (untrained: their predictions are rough, which is what a
repair is for), recorded as the checkpoints of iterations 0 and 1.
"""
import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from click.testing import CliRunner

from orchestrator.cli import main
from gtl_pipeline.config import config_to_yaml, parse_config
from gtl_pipeline.network import TrajectoryNet
from gtl_pipeline.planner import (PlanInputError, Planner, PlannerError, RepairUnavailableError, Step,
                                  TaskOutOfRangeError)
from gtl_pipeline.training import load_checkpoint, save_checkpoint
from storage import CheckpointError, CorruptShardError, RunDir

torch.set_num_threads(1)

RAW = {"problem": {"name": "swingup", "intervals": 30, "L_T": 64},
       "network": {"n_hidden_layers": 1, "hidden_size": 16, "n_up": 3, "kernel_size": 3},
       "training": {"num_threads": 1}}
TASK = {"pole_mass": 0.3, "pole_length": 0.55, "T_min": 1.5, "T_max": 1.9, "initial_angle": 0.2}
THETA = 1  # pole_theta: the swing-up's metric channel


def _tau_args(**changes) -> list[str]:
    out = []
    for name, value in {**TASK, **changes}.items():
        out += ["--tau", f"{name}={value}"]
    return out


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("planner")
    cfg = parse_config(RAW)
    pb = cfg.make_problem()
    ts = pb.task_space
    rng = np.random.default_rng(0)
    tau = ts.low + (ts.high - ts.low) * rng.random((6, ts.m))
    tau[:, 4] = np.abs(tau[:, 4]) + 0.05  # one swing direction: a mean that is a swing
    solver = pb.build()
    sols = [solver.solve(t) for t in tau]
    assert all(s.success for s in sols)
    X, T = np.stack([s.X for s in sols]), np.array([s.T for s in sols])
    rd = RunDir(root / "run")
    rd.create(cfg.raw, config_to_yaml(cfg))
    meta = {"problem": pb.name, "state_names": pb.state_names, "param_names": ts.names,
            "param_low": [float(v) for v in ts.low], "param_high": [float(v) for v in ts.high]}
    for k in (0, 1):
        torch.manual_seed(k)
        net = TrajectoryNet(ts.m, pb.p, pb.L_T, cfg.network)
        net.fit_normalisation(tau, X, T)
        path = rd.checkpoint_path(k)
        path.parent.mkdir(parents=True, exist_ok=True)
        save_checkpoint(path, net, {**meta, "iteration": k})
        rd.record_shard(k, "checkpoint", path, len(tau))  # seals it too
    unrecorded = rd.checkpoint_path(2)  # a file the manifest never recorded: not the latest checkpoint
    unrecorded.parent.mkdir()
    shutil.copy(rd.checkpoint_path(0), unrecorded)
    lone = root / "elsewhere" / "W1.pt"
    lone.parent.mkdir()
    shutil.copy(rd.checkpoint_path(1), lone)
    config = root / "elsewhere" / "config.yaml"
    config.write_text(yaml.safe_dump(RAW))
    return {"rd": rd, "root": root, "lone": lone, "config": config, "problem": pb,
            "planner": Planner.load(rd.root)}


def test_run_dir_gives_its_latest_recorded_checkpoint(run):
    rd, planner = run["rd"], run["planner"]
    assert planner.iteration == 1 and Path(planner.source) == rd.checkpoint_path(1)
    assert planner.can_repair and planner.problem.L_T == 64 and planner.metric_unit == "rad"
    net1, _ = load_checkpoint(rd.checkpoint_path(1))
    vec = np.array([TASK[n] for n in planner.param_names])
    step = planner.plan(TASK)
    np.testing.assert_allclose(step.X, net1.predict(vec)[0][0], atol=1e-6)
    assert Planner.load(rd.root, iteration=0, outputs=False).iteration == 0
    with pytest.raises(PlannerError, match=r"iteration 5: .*recorded: \[0, 1\]"):
        Planner.load(rd.root, iteration=5, outputs=False)


def test_plan_without_repair_is_the_prediction_with_its_torques(run):
    planner, pb = run["planner"], run["problem"]
    step = planner.plan(TASK)
    assert isinstance(step, Step) and not step.repaired and not step.converged
    assert step.X.shape == (pb.L_T, pb.p) and step.U.shape == (pb.L_T, pb.q) and step.extras == {}
    assert step.repair_iterations == 0 and step.moved == 0.0 and step.repair_cpu_s == 0.0
    assert step.status == "predicted" and step.in_range is True and step.repair_budget is None
    assert 0 < step.latency_s < 1.0 and step.outputs_s > 0
    np.testing.assert_array_equal(step.X, step.X_predicted)
    assert step.tau == TASK and step.state_names == tuple(pb.state_names)
    assert np.all(np.isfinite(step.U))
    with pytest.raises(dataclasses.FrozenInstanceError):
        step.T = 1.0
    with pytest.raises(ValueError):
        step.X[0, 0] = 1.0  # read-only arrays
    json.dumps(step.to_dict(), allow_nan=False)
    # a sequence in param_names order is the same task
    np.testing.assert_array_equal(planner.plan([TASK[n] for n in planner.param_names]).X, step.X)


@pytest.mark.parametrize("change, error, words", [
    ({"initial_angle": 5.0}, TaskOutOfRangeError, ["initial_angle=5", "[-0.5, 0.5]", "allow_extrapolation"]),
    ({"pole_mass": 0.1}, TaskOutOfRangeError, ["pole_mass=0.1", "[0.2, 0.4]"]),
    ({"pole_mass": float("nan")}, PlanInputError, ["pole_mass", "finite"]),
    ({"T_max": float("inf")}, PlanInputError, ["T_max", "finite"]),
    ({"T_max": "2"}, PlanInputError, ["T_max", "number"]),
    ({"T_max": True}, PlanInputError, ["T_max", "number"]),
    ({"spin": 1.0}, PlanInputError, ["unknown ['spin']"]),
    ({"initial_angle": None}, PlanInputError, ["missing ['initial_angle']"]),
])
def test_bad_tasks_are_refused_with_one_clear_error(run, change, error, words):
    tau = {k: v for k, v in {**TASK, **change}.items() if v is not None}
    with pytest.raises(error) as info:
        run["planner"].plan(tau)
    assert isinstance(info.value, ValueError)
    for w in words:
        assert w in str(info.value), (w, str(info.value))


def test_extrapolation_is_allowed_only_when_asked(run):
    planner = run["planner"]
    step = planner.plan({**TASK, "initial_angle": 0.6}, allow_extrapolation=True)
    assert step.in_range is False and np.all(np.isfinite(step.X))
    with pytest.raises(PlanInputError, match="finite"):  # NaN is refused even then
        planner.plan({**TASK, "initial_angle": float("nan")}, allow_extrapolation=True)
    with pytest.raises(PlanInputError, match="5 values"):
        planner.plan([0.3, 0.5])


def test_repair_within_a_budget_and_to_convergence(run):
    planner = run["planner"]
    short = planner.plan(TASK, repair=True, repair_iterations=2)
    assert short.repaired and not short.converged and short.outcome == "failed"
    assert short.repair_iterations <= 2 and short.repair_budget == 2 and short.status == "Maximum_Iterations_Exceeded"
    assert np.all(np.isfinite(short.X)) and short.repair_cpu_s > 0  # the last iterate: can still be validated
    full = planner.plan(TASK, repair=True, repair_iterations=200)
    assert full.repaired and full.converged and full.outcome in ("solved", "acceptable")
    assert 0 < full.repair_iterations <= 200 and full.repair_cpu_s > 0
    assert full.moved == pytest.approx(np.max(np.abs(full.X[:, THETA] - full.X_predicted[:, THETA])))
    assert full.moved > 0 and full.U.shape == (64, 1)
    assert TASK["T_min"] - 1e-6 <= full.T <= TASK["T_max"] + 1e-6
    assert abs(abs(full.X[-1, THETA]) - np.pi) < 1e-4  # the repaired step ends upright
    np.testing.assert_array_equal(full.X_predicted, planner.plan(TASK).X)
    with pytest.raises(PlannerError, match="repair_iterations"):
        planner.plan(TASK, repair=True, repair_iterations=0)


def test_a_lone_checkpoint_predicts_and_needs_a_problem_config_to_repair(run):
    lone = Planner.load(run["lone"])
    assert lone.problem is None and not lone.can_repair and lone.iteration == 1
    step = lone.plan(TASK)
    assert step.U is None and step.extras is None
    np.testing.assert_array_equal(step.X, run["planner"].plan(TASK).X)  # the same network
    with pytest.raises(TaskOutOfRangeError, match=r"\[-0.5, 0.5\]"):  # the ranges it records
        lone.plan({**TASK, "initial_angle": 0.7})
    with pytest.raises(RepairUnavailableError, match="run directory.*problem config"):
        lone.plan(TASK, repair=True)
    given = Planner.load(run["lone"], problem_config=run["config"])
    assert given.plan(TASK, repair=True, repair_iterations=200).converged
    other = dict(RAW, problem={**RAW["problem"], "L_T": 80})
    with pytest.raises(PlannerError, match="does not match the problem config.*L_T=64"):
        Planner.load(run["lone"], problem_config=other)
    with pytest.raises(PlannerError, match="whose own config is used"):
        Planner.load(run["rd"].checkpoint_path(1), problem_config=run["config"])


def test_corrupt_checkpoints_are_refused(run, tmp_path):
    lone = tmp_path / "W.pt"
    data = bytearray(run["lone"].read_bytes())
    data[len(data) // 2] ^= 0x01
    lone.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="differs from the digest"):
        Planner.load(lone)
    copy = tmp_path / "run"
    shutil.copytree(run["rd"].root, copy)
    inside = RunDir(copy).checkpoint_path(1)
    inside.write_bytes(bytes(data))
    with pytest.raises(CorruptShardError):
        Planner.load(copy)
    with pytest.raises(CorruptShardError):
        Planner.load(inside)


# ---------------------------------------------------------------------------------------- gtl plan
def _cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def _refused(res, *words) -> str:
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1 and "Traceback" not in res.stderr, (res.exit_code, res.stderr)
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def test_gtl_plan_json_and_summary(run, tmp_path):
    res = _cli("plan", "--run-dir", run["rd"].root, *_tau_args(), "--json")
    assert res.exit_code == 0, res.stderr
    d = json.loads(res.stdout)
    assert d["iteration"] == 1 and d["repaired"] is False and np.array(d["U"]).shape == (64, 1)
    assert d["tau"] == TASK and np.array(d["X"]).shape == (64, 4)
    res = _cli("plan", "--checkpoint", run["lone"], "--config", run["config"], *_tau_args(), "--repair",
               "--repair-iterations", 200, "--json", "--out", tmp_path / "step.npz")
    assert res.exit_code == 0, res.stderr
    d = json.loads(res.stdout)
    assert d["converged"] is True and d["moved"] > 0 and d["moved_unit"] == "rad"
    with np.load(tmp_path / "step.npz") as f:
        np.testing.assert_allclose(f["X"], np.array(d["X"]))
        assert f["U"].shape == (64, 1)
    res = _cli("plan", "--run-dir", run["rd"].root, *_tau_args(), "--repair", "--repair-iterations", 2)
    assert res.exit_code == 0 and "NOT converged" in res.stdout and "2/2 iterations" in res.stdout, res.output
    res = _cli("plan", "--checkpoint", run["lone"], *_tau_args())
    assert res.exit_code == 0 and "U, extras: none" in res.stdout, res.output


@pytest.mark.parametrize("args, words", [
    (_tau_args(initial_angle=5), ["--tau initial_angle=5 is outside [-0.5, 0.5]", "--allow-extrapolation"]),
    (_tau_args(initial_angle="nan"), ["--tau initial_angle", "finite"]),
    (_tau_args() + ["--tau", "spin=1"], ["--tau", "unknown ['spin']"]),
    (["--tau", "pole_mass"], ["--tau", "name=value"]),
    (_tau_args() + ["--iteration", "7"], ["iteration 7", "recorded: [0, 1]"]),
])
def test_gtl_plan_refuses_bad_input_with_one_line(run, args, words):
    _refused(_cli("plan", "--run-dir", run["rd"].root, *args), *words)


def test_gtl_plan_refuses_ambiguous_sources_and_a_repair_without_problem(run):
    _refused(_cli("plan", "--run-dir", run["rd"].root, "--checkpoint", run["lone"], *_tau_args()), "exactly one")
    _refused(_cli("plan", *_tau_args()), "exactly one")
    _refused(_cli("plan", "--checkpoint", run["lone"], *_tau_args(), "--repair"), "--run-dir", "--config")
    _refused(_cli("plan", "--run-dir", run["rd"].root, "--config", run["config"], *_tau_args()), "--config")


def test_gtl_predict_still_parses_tau_the_same_way(run):
    ckpt = run["rd"].checkpoint_path(1)
    _refused(_cli("predict", "--checkpoint", ckpt, *_tau_args(initial_angle="abc")), "--tau initial_angle", "'abc'")
    _refused(_cli("predict", "--checkpoint", ckpt, *_tau_args(), "--tau", "pole_mass=0.25"), "more than once")
    res = _cli("predict", "--checkpoint", ckpt, *_tau_args(), "--json")
    assert res.exit_code == 0 and json.loads(res.stdout)["in_training_range"] is True, res.stderr
