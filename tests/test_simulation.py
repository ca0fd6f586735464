"""Closed-loop simulation in MuJoCo (gtl_pipeline/simulation): the model follows the morphology, the
optimum of a task walks under the joint controller, a walk is written as MCAP for Foxglove, and
`gtl simulate` runs and refuses bad input with one line.

The optimum is the shipped fixture tests/data/walk_centre_optimum.npz (the centre task on a flat
floor, solved by the project's solver), made by

    python benchmarks/closed_loop.py fixture --config configs/talos_walk.yaml --out tests/data/walk_centre_optimum.npz
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")

from gtl_pipeline.robots import talos  # noqa: E402
from gtl_pipeline.simulation.controller import JointTracker  # noqa: E402
from gtl_pipeline.simulation.metrics import walk_metrics  # noqa: E402
from gtl_pipeline.simulation.model import SimModel, morphology_of  # noqa: E402
from gtl_pipeline.simulation.walk import PlannedStep, simulate_walk  # noqa: E402

FIXTURE = Path(__file__).parent / "data" / "walk_centre_optimum.npz"
REGENERATE = ("python benchmarks/closed_loop.py fixture --config configs/talos_walk.yaml "
              "--out tests/data/walk_centre_optimum.npz")


@pytest.fixture(scope="module")
def centre():
    z = np.load(FIXTURE)
    tau = dict(zip([str(n) for n in z["param_names"]], z["tau"].tolist()))
    step = PlannedStep(tau=tau, X=z["X"], T=float(z["T"]), U=z["U"], base_v0=z["extra_base_v"][0])
    sim = SimModel.build(morphology_of(tau))
    # The plan's torques are those of the model it was solved for: a changed mass model needs a new fixture.
    assert sim.mass == pytest.approx(float(z["model_mass"]), rel=1e-6), \
        f"the robot's mass model changed since the fixture was solved: regenerate it with `{REGENERATE}`"
    return step, sim


def test_the_simulator_model_is_the_planners_model_of_each_morphology():
    import mujoco

    short = morphology_of({"height": 1.6, "weight": 55.0, "thigh_length": 0.35, "shank_length": 0.30})
    tall = morphology_of({"height": 1.9, "weight": 90.0, "thigh_length": 0.41, "shank_length": 0.35})
    for morph in (short, tall):
        sim = SimModel.build(morph)
        pm = talos.load_talos_legs(**morph)
        assert float(np.sum(sim.mj.body_mass)) == pytest.approx(sum(i.mass for i in pm.inertias), rel=1e-9)
        assert sim.mj.nu == 12 and list(sim.tau_max) == list(pm.effortLimit[6:])
        d = mujoco.MjData(sim.mj)
        d.qpos[2] = 1.0
        d.qpos[3] = 1.0
        mujoco.mj_forward(sim.mj, d)
        knee = d.xpos[sim.mj.body("leg_left_4_link").id]
        ankle = d.xpos[sim.mj.body("leg_left_5_link").id]
        assert np.linalg.norm(knee - ankle) == pytest.approx(0.325 * morph["shank_scale"], abs=1e-9)
    assert SimModel.build(short).mass < SimModel.build(tall).mass


def test_the_optimum_walks_and_tracks(centre):
    step, sim = centre
    log = simulate_walk(sim, [step] * 4)
    m = walk_metrics(log)
    assert not m["fell"] and m["steps_completed"] == 4
    assert m["tracking_p95_rad"] < 0.005  # measured 0.0016 (docs/simulation.md); the paper's controller: 0.01
    assert abs(m["speed_ratio"] - 1.0) < 0.08
    assert m["torque_saturated"] < 0.05
    # both feet took turns: each sole carried the robot in its own stance
    for side in (0, 1):
        assert np.all(log.normal_force[(log.stance == side) & (log.t - log.step_start[log.step_index] > 0.2), side]
                      > 300)


def test_without_feed_forward_and_with_soft_gains_the_same_plan_falls(centre):
    step, sim = centre
    soft = JointTracker.default(sim, kp=[200.0] * 6, kd=[5.0] * 6, feedforward=False)
    m = walk_metrics(simulate_walk(sim, [step] * 4, soft))
    assert m["fell"] and m["steps_completed"] < 4


def test_a_walk_is_written_as_mcap_for_foxglove(centre, tmp_path):
    import pinocchio as pin
    from mcap.reader import make_reader

    from gtl_pipeline.simulation.recording import write_walk
    from storage.mcap_walks import read_walk_mcap

    step, sim = centre
    log = simulate_walk(sim, [step])
    path = write_walk(tmp_path / "walk.mcap", log, sim, {"fell": log.fell}, every=2)
    n = len(log.t[::2])
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    schemas = {s.name: s.encoding for s in summary.schemas.values()}
    assert schemas == {"foxglove.JointStates": "jsonschema", "foxglove.FrameTransforms": "jsonschema",
                       "std_msgs/String": "jsonschema"}
    topics = {c.topic: summary.statistics.channel_message_counts[cid] for cid, c in summary.channels.items()}
    assert topics == {"/joint_states": n, "/tf": n, "/robot_description": 1}
    back = read_walk_mcap(path)
    assert back["attachments"] == ["robot.urdf"] and back["summary"] == {"fell": False}
    np.testing.assert_allclose(back["q"], log.q[::2], atol=1e-12)
    np.testing.assert_allclose(back["base_pose"], log.base_q[::2], atol=1e-12)
    # the URDF is the simulated robot: its kinematics at the logged state put the left sole where MuJoCo had it
    model = pin.buildModelFromXML(back["urdf"], pin.JointModelFreeFlyer())
    assert model.nq == 19 and set(talos.LEG_JOINT_NAMES) <= set(model.names)
    data = model.createData()
    i = len(log.t) // 2
    q = np.concatenate([log.base_q[i], np.zeros(12)])
    for j, name in enumerate(log.joint_names):
        q[model.joints[model.getJointId(name)].idx_q] = log.q[i, j]
    pin.framesForwardKinematics(model, data, q)
    sole = data.oMf[model.getFrameId(talos.LEFT_SOLE_FRAME)].translation
    assert abs(sole[2]) < 0.005 and np.linalg.norm(sole[:2]) < 0.01  # the stance sole stays at the origin


def test_task_sequences_change_only_the_named_parameters_within_the_central_ranges():
    from gtl_pipeline.config import load_config
    from gtl_pipeline.simulation.tasks import central_ranges, sample_walk

    ts = load_config(Path(__file__).parents[1] / "configs" / "talos_walk.yaml").make_problem().task_space
    seq = sample_walk(ts, 20, np.random.default_rng(0))
    lo, hi = central_ranges(ts)
    names = list(ts.names)
    V = np.array([[t[n] for n in names] for t in seq])
    changing = {names[i] for i in np.flatnonzero(np.ptp(V, axis=0) > 0)}
    assert changing == {"step_length", "duration"}
    assert np.all(V[:, names.index("step_height")] == 0) and np.all(V[:, names.index("ground_slope")] == 0)
    free = [i for i, n in enumerate(names) if n not in ("step_height", "ground_slope")]
    assert np.all(V[:, free] >= lo[free]) and np.all(V[:, free] <= hi[free])
    with pytest.raises(ValueError, match="not in the task space"):
        sample_walk(ts, 2, np.random.default_rng(0), vary=["speed"])


def test_simulate_command_runs_a_plan_file_and_refuses_bad_input(tmp_path):
    from click.testing import CliRunner

    from gtl_pipeline.simulation.command import simulate

    runner = CliRunner()
    out = tmp_path / "walk.mcap"
    r = runner.invoke(simulate, ["--plan-file", str(FIXTURE), "--steps", "2", "--json", "--mcap", str(out)])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert d["summary"]["no_fall"] == 1 and d["walks"][0]["steps_completed"] == 2 and out.is_file()
    assert d["summary"]["lift_assist_m"] == 0.01 and "lift-off assist" in d["summary"]["controller"]  # the default
    r = runner.invoke(simulate, ["--plan-file", str(FIXTURE), "--steps", "2", "--json", "--lift-assist", "0"])
    off = json.loads(r.output)["summary"]
    assert r.exit_code == 0 and off["lift_assist_m"] == 0.0 and off["controller"] == "joint PD + balance"
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a step")
    for args, words in ((["--steps", "2"], "nothing to simulate"),
                        (["--plan-file", str(bad)], "not a step file"),
                        (["--plan-file", str(FIXTURE), "--repair"], "already planned"),
                        (["--run-dir", str(tmp_path / "missing")], "no such directory"),
                        (["--plan-file", str(FIXTURE), "--lift-assist", "0.5"], "--lift-assist")):
        r = runner.invoke(simulate, args)
        assert r.exit_code == 2, (args, r.output)
        assert words in r.output and len(r.output.strip().splitlines()) == 1, r.output


def test_a_replan_hook_gets_the_measured_state_in_the_steps_frame_and_its_step_is_executed(centre):
    from gtl_pipeline.robots.mirror import mirror_q

    step, sim = centre
    seen = []

    def replan(k, state, planned):
        seen.append((k, state.copy()))
        if k == 2:  # step 2 replaced: the same plan under another name, executed from where the robot is
            return planned.with_record(source="replanned")
        return None

    log = simulate_walk(sim, [step] * 3, replan=replan)
    assert [k for k, _ in seen] == [1, 2] and not log.fell
    for k, state in seen:
        assert state.shape == (24,)
        # the robot at the switch is near where the periodic plan starts, in the step's left-stance frame
        # (mirrored on odd steps): positions within the tracking error; the unmirrored state is not
        assert np.max(np.abs(state[:12] - step.X[0, :12])) < 0.03
        if k % 2:
            assert np.max(np.abs(mirror_q(state[:12]) - step.X[0, :12])) > 0.1
    assert [s.source for s in log.steps] == ["", "", "replanned"]


def test_the_velocity_blend_softens_the_damping_at_a_switch_and_nothing_else(centre):
    step, sim = centre
    plain = simulate_walk(sim, [step] * 2)
    soft = simulate_walk(sim, [step] * 2, velocity_blend=True)
    assert not plain.fell and not soft.fell
    first = plain.step_index == 0
    np.testing.assert_array_equal(plain.torque[first], soft.torque[first])  # step 0 is not blended
    at_switch = np.flatnonzero(plain.step_index == 1)[0]
    # the plan's impact jump meets the damping term in the plain walk (measured 110 N m at the switch;
    # the two walks diverge afterwards, as any two controllers' do)
    assert np.abs(plain.torque[at_switch] - soft.torque[at_switch]).max() > 50.0
    none = simulate_walk(sim, [step] * 2, velocity_blend=True, blend=0.0)  # no window: nothing to blend
    np.testing.assert_array_equal(none.torque, simulate_walk(sim, [step] * 2, blend=0.0).torque)


def test_the_trailing_soles_load_at_lift_off_is_measured_per_step(centre):
    from dataclasses import replace

    from gtl_pipeline.simulation.metrics import TRAILING_WINDOW, trailing_load

    step, sim = centre
    log = simulate_walk(sim, [step] * 3)
    m = walk_metrics(log)
    assert len(m["trailing_load_steps"]) == 3
    assert m["trailing_load_max"] < 0.2  # the centre task's optimum, joint tracking alone: measured 0.095
    # the same walk with step 1's trailing (left) sole carrying a third of the total early in the step
    fz = log.normal_force.copy()
    t1 = log.step_start[1]
    w = (log.step_index == 1) & (log.t - t1 >= 0.01) & (log.t - t1 <= TRAILING_WINDOW * step.T)
    assert w.sum() >= 10
    total = fz[w].sum(axis=1)
    fz[w, 0], fz[w, 1] = total / 3, 2 * total / 3
    forced = trailing_load(replace(log, normal_force=fz))
    assert forced["trailing_load_steps"][1] == pytest.approx(1 / 3)
    assert forced["trailing_load_worst_step"] == 1 and forced["trailing_load_max"] == pytest.approx(1 / 3)
    assert forced["trailing_load_steps"][0] == pytest.approx(m["trailing_load_steps"][0])


def test_the_lift_assist_raises_the_trailing_soles_reference_early_in_each_step_only(centre):
    from gtl_pipeline.simulation.balance import swing_descent
    from gtl_pipeline.simulation.walk import LIFT_END, LIFT_HOLD, _lift_profile

    s = np.linspace(0.0, 1.0, 2001)
    p, dp = _lift_profile(s)
    assert p[0] == 0.0 and p[s >= LIFT_END].max() == 0.0 and np.all((p >= 0) & (p <= 1))
    assert p[np.searchsorted(s, LIFT_HOLD) - 1] == pytest.approx(1.0)
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (dp[1:] + dp[:-1]) * np.diff(s))])
    np.testing.assert_allclose(integral, p, atol=1e-4)  # dp is p's derivative
    step, sim = centre
    plain = simulate_walk(sim, [step] * 2, stop_on_fall=False)
    lifted = simulate_walk(sim, [step] * 2, stop_on_fall=False, lift_assist=0.01)
    assert not lifted.fell
    up = -swing_descent(sim, step.X[0, :12], stance=0)  # step 0: left stance, the right sole trails
    assert np.abs(up[:6]).max() == 0 and np.abs(up[6:]).max() > 0
    t0 = lifted.step_start[0]
    w = (lifted.step_index == 0) & (lifted.t - t0 <= 0.9 * LIFT_HOLD * step.T) & (lifted.t - t0 >= 0.1 * step.T)
    n = min(len(plain.t), len(lifted.t))
    d = (lifted.q_ref[:n] - plain.q_ref[:n])[w[:n]]
    np.testing.assert_allclose(d, np.outer(d @ up / (up @ up), up), atol=1e-9)  # along the lift direction only
    np.testing.assert_allclose(d[len(d) // 2], 0.01 * up, atol=1e-9)  # held at the full lift
    late = (lifted.step_index[:n] == 0) & (lifted.t[:n] - t0 >= LIFT_END * step.T)
    np.testing.assert_allclose(lifted.q_ref[:n][late], plain.q_ref[:n][late], atol=1e-12)  # the landing is the plan's
