"""Short solves of reduced-size walking problems (8 knots), checked with Pinocchio (not the CasADi code)."""
import casadi as ca
import numpy as np
import pinocchio as pin
import pytest

from gtl_pipeline.config import ConfigError
from gtl_pipeline.problems.talos_walk import TalosWalkProblem
from gtl_pipeline.problems.talos_walk.problem import COST_TERMS, cost_split
from gtl_pipeline.problems.talos_walk.profile import swing_profile
from gtl_pipeline.problems.talos_walk.validator import VALIDATOR, impact_loss, morphology, validate_walking_trajectory
from gtl_pipeline.robots import (
    LEFT_SOLE_FRAME, RIGHT_SOLE_FRAME, SOLE_HALF_LENGTH, SOLE_HALF_WIDTH, load_talos_legs, mirror_joints, talos,
)
from gtl_pipeline.robots.casadi_dynamics import SymbolicModel

pytestmark = pytest.mark.slow  # walking solves (make test-fast leaves them out)

CONFIG = {"name": "talos_walk", "knots": 8, "L_T": 50}
# the smooth variant on the SX graph: its blocks (T a variable) would be one more compile for the suite;
# compiled and SX evaluate the same NLP (tests/test_solver_layer.py)
SMOOTH = {**CONFIG, "variant": "smooth", "solver": {"codegen": "off"}}
# The 'linear_acceleration' scheme's samples are its interpolant (a linear, v quadratic, q cubic):
# the default tolerances hold at 8 knots too (the 'smooth' variant's trapezoidal samples need more).
TOL8 = {}
TOL8_TRAPEZOIDAL = {"inverse_dynamics_joints": 15.0, "inverse_dynamics_base_force": 150.0,
                    "inverse_dynamics_base_moment": 30.0}


def _centre(pb, **changes):
    t = dict(zip(pb.task_space.names, 0.5 * (pb.task_space.low + pb.task_space.high)))
    t.update(changes)
    return t, np.array([t[n] for n in pb.task_space.names])


def test_config_errors_and_variants():
    with pytest.raises(ConfigError, match="problem.bogus"):
        TalosWalkProblem({**CONFIG, "bogus": 1})
    with pytest.raises(ConfigError, match="problem.task_space.step_length"):
        TalosWalkProblem({**CONFIG, "task_space": {"step_length": [0.2, 0.1]}})
    with pytest.raises(ConfigError, match="problem.task_space.T_min"):
        TalosWalkProblem({**SMOOTH, "task_space": {"T_min": [0.6, 0.9], "T_max": [0.8, 1.0]}})
    with pytest.raises(ConfigError, match="problem.task_space.T_min"):  # not a task of the energy variant
        TalosWalkProblem({**CONFIG, "task_space": {"T_min": [0.6, 0.7]}})
    with pytest.raises(ConfigError, match="problem.knots"):
        TalosWalkProblem({**CONFIG, "knots": 2})
    with pytest.raises(ConfigError, match="problem.variant"):
        TalosWalkProblem({**CONFIG, "variant": "fast"})
    with pytest.raises(ConfigError, match="problem.friction_model"):
        TalosWalkProblem({**CONFIG, "friction_model": "cone"})
    pb = TalosWalkProblem(CONFIG)
    assert pb.task_space.m == 16 and len(pb.state_names) == 24 and pb.state_names[12] == "leg_left_1_joint_vel"
    assert {"height", "weight", "thigh_length", "shank_length", "step_length", "step_width", "duration",
            "clearance", "step_height"} <= set(pb.task_space.names)
    assert pb.opts["friction_model"] == "inscribed" and pb.opts["cost"] == "energy"
    sm = TalosWalkProblem(SMOOTH)
    assert sm.task_space.names == ["step_length", "step_width", "clearance", "T_min", "T_max",
                                   "thigh_scale", "shank_scale", "payload_mass"]
    assert sm.opts["posture_weight"] == 0.1 and sm.opts["yaw_torque_mu"] is None
    # an explicit option overrides the variant's preset
    assert TalosWalkProblem({**SMOOTH, "posture_weight": 0.05}).opts["posture_weight"] == 0.05


def test_patient_model_and_slope_gravity_match_pinocchio():
    """The problem's 11-entry morphology (the coupled patient-exoskeleton model: the patient's HAT on
    the pelvis, the patient's legs on the stretched leg links) and a tilted gravity, CasADi vs Pinocchio."""
    morph = talos.patient_morphology(1.8, 80.0, 0.40, 0.31)
    pb = TalosWalkProblem(CONFIG)
    t, tau = _centre(pb, height=1.8, weight=80.0, thigh_length=0.40, shank_length=0.31)
    m9 = np.asarray(ca.DM(pb.task_quantities(tau)["morph"])).ravel()
    assert len(m9) == 11 and tuple(m9[9:]) == (1.8, 80.0)
    model = load_talos_legs(**morph)
    rigid = load_talos_legs()  # the robot's links: 90.27 kg, of which the upper body (55.12 kg) is replaced
    exo_stretch = sum(rigid.inertias[rigid.getJointId(n)].mass * (s - 1) for names, s in (
        (talos.THIGH_BODIES, 0.40 / talos.THIGH_LENGTH), (talos.SHANK_BODIES, 0.31 / talos.SHANK_LENGTH)) for n in names)
    assert sum(I.mass for I in model.inertias) == pytest.approx(
        90.272192 - 55.123 + talos.pelvis_inertia().mass + exo_stretch + 80.0, abs=1e-2)  # the whole patient
    a = 0.1
    gvec = 9.81 * np.array([-np.sin(a), 0.0, -np.cos(a)])
    model.gravity = pin.Motion(gvec, np.zeros(3))
    data = model.createData()
    sm = SymbolicModel()
    q, v, ac = ca.SX.sym("q", 19), ca.SX.sym("v", 18), ca.SX.sym("a", 18)
    F = ca.Function("f", [q, v, ac], [sm.rnea(q, v, ac, ca.DM(m9), gravity=ca.DM(gvec)), sm.total_mass(ca.DM(m9))])
    rng = np.random.default_rng(0)
    for _ in range(3):
        qn = pin.randomConfiguration(model, -np.ones(19), np.ones(19))
        vn, an = rng.normal(size=18), rng.normal(size=18)
        tau, mass = (np.asarray(x).ravel() for x in F(qn, vn, an))
        np.testing.assert_allclose(tau, pin.rnea(model, data, qn, vn, an), atol=1e-9)
    assert mass[0] == pytest.approx(sum(I.mass for I in model.inertias))
    assert morphology({"height": 1.8, "weight": 80.0, "thigh_length": 0.40, "shank_length": 0.31}) == morph
    assert pb.total_mass(t) == pytest.approx(float(mass[0]))
    # per-joint motor constants: Joule weights 160 / tau_max (knee 300 N m: 0.53; hip yaw, ankle roll 100 N m: 1.6)
    np.testing.assert_allclose(pb.effort_weights()[:6], [1.6, 1.0, 1.0, 160 / 300, 1.0, 1.6])
    assert np.all(TalosWalkProblem(SMOOTH).effort_weights() == 1.0)


@pytest.fixture(scope="module")
def energy():
    pb = TalosWalkProblem(CONFIG)
    return pb, pb.build()


@pytest.fixture(scope="module")
def flat(energy):
    pb, solver = energy
    t, tau = _centre(pb)
    return t, solver.solve(tau)


@pytest.fixture(scope="module")
def stairs(energy):
    pb, solver = energy
    t, tau = _centre(pb, step_height=0.08, ground_slope=0.05, apex_timing=0.6)
    return t, solver.solve(tau)


def test_energy_step_converges_and_validates(energy, flat):
    pb, _ = energy
    t, res = flat
    assert res.outcome == "solved", res.status
    assert res.X.shape == (50, 24) and res.U.shape == (50, 12) and res.extras["cost_terms"].shape == (50, len(COST_TERMS))
    assert res.T == pytest.approx(t["duration"], abs=1e-9)  # the duration is a task parameter
    tol = VALIDATOR.tolerances(CONFIG, TOL8)
    rep = validate_walking_trajectory(VALIDATOR.model_cache, t, res.X, res.T, res.U, res.extras, tol=tol)
    assert rep.passed, rep.summary()
    # the NLP's contact model: inscribed pyramid, yaw torque limit (stored wrench, between knots too)
    F = res.extras["stance_wrench"]
    assert np.all(np.abs(F[:, :2]).max(1) <= 0.6 / np.sqrt(2) * F[:, 2] + 2.0)
    assert np.all(np.abs(F[:, 5]) <= 0.02 * F[:, 2] + 3.0)
    assert rep.details["min_stance_knee"] > 0.2  # the pelvis height, not the knee bound, bends the knee


def test_touchdown_is_an_upper_bound(energy, flat):
    """problem.touchdown 'bound': the landing sole's normal speed is at most touchdown_speed (the
    validator checks the bound: a faster landing fails it, a slower one passes)."""
    pb, solver = energy
    t, res = flat
    V = pb.split_numeric(res.w)
    tq = pb.task_quantities(np.array([t[n] for n in pb.task_space.names]))
    N = pb.N
    vr = np.asarray(pb._functions()["knot"](V["q"][:, N], V["v"][:, N], V["a"][:, N], V["vb"][:, N], V["ab"][:, N],
                                            V["f"][:, N] * 100.0, ca.DM(tq["morph"]), ca.DM(tq["gravity"]))[8]).ravel()
    assert vr[2] >= -t["touchdown_speed"] - 1e-6
    tol = VALIDATOR.tolerances(CONFIG, TOL8)
    slower = validate_walking_trajectory(VALIDATOR.model_cache, dict(t, touchdown_speed=0.3), res.X, res.T, tol=tol)
    assert slower.violations["touchdown_speed"] == 0.0
    faster = validate_walking_trajectory(VALIDATOR.model_cache, dict(t, touchdown_speed=max(0.0, -vr[2] - 0.05)),
                                         res.X, res.T, tol=tol)
    assert "touchdown_speed" in faster.failed_checks
    _, _, lbg, ubg = solver.tr.bounds(np.array([t[n] for n in pb.task_space.names]))
    rows = [r for name, a, b in solver.tr.constraint_groups if name == "touchdown_speed" for r in range(a, b)]
    assert len(rows) == 1 and np.asarray(lbg)[rows[0]] == 0 and np.isinf(np.asarray(ubg)[rows[0]])
    eq = TalosWalkProblem({**CONFIG, "touchdown": "equality"}).opts["touchdown"]
    assert eq == "equality"
    with pytest.raises(ConfigError, match="problem.touchdown"):
        TalosWalkProblem({**CONFIG, "touchdown": "soft"})


def test_cost_split(energy, flat):
    """Stored cumulative terms: the last row is the split of J; the impact term is Pinocchio's loss."""
    pb, _ = energy
    t, res = flat
    split = cost_split(res.extras["cost_terms"])
    assert split["total"] == pytest.approx(res.cost, rel=1e-9)
    assert sum(v for k, v in split.items() if k != "total") == pytest.approx(res.cost, rel=1e-9)
    assert np.all(np.diff(res.extras["cost_terms"][:, 0]) >= -1e-12)  # cumulative, non-decreasing
    assert split["impact_loss"] > 0
    wm = VALIDATOR.model_cache.get(**morphology(t))
    from gtl_pipeline.problems.talos_walk.validator import stance_dynamics

    sd = stance_dynamics(wm, res.X, res.T)
    assert split["impact_loss"] == pytest.approx(impact_loss(wm, sd.q[-1], sd.v[-1]), rel=1e-5)
    reg = split["posture_reg"] + split["accel_reg"] + split["jerk_reg"]
    assert reg < 0.1 * res.cost  # 8 knots; at the default 20 knots < 5 % (docs/walking.md)


def test_stairs_on_a_slope(energy, stairs):
    """Stairs: the landing sole at z = +h, the trailing one at -h, the pelvis climbs h per step;
    periodic through the mirror map (the vertical shift is invisible to the joints)."""
    pb, _ = energy
    t, res = stairs
    assert res.outcome == "solved", res.status
    tol = VALIDATOR.tolerances(CONFIG, TOL8)
    rep = validate_walking_trajectory(VALIDATOR.model_cache, t, res.X, res.T, res.U, res.extras, tol=tol)
    assert rep.passed, rep.summary()
    assert rep.violations["landing_position"] < 1e-6 and rep.violations["initial_foot_position"] < 1e-6
    bz = res.extras["base_q"][:, 2]
    assert bz[-1] - bz[0] == pytest.approx(0.08, abs=1e-6)
    # a flat-ground check of the same step fails: the feet are not where a flat step puts them
    flat_t = dict(t, step_height=0.0)
    rep = validate_walking_trajectory(VALIDATOR.model_cache, flat_t, res.X, res.T, tol=tol)
    assert "landing_position" in rep.failed_checks
    # ... and with vertical gravity the implied stance wrench no longer matches the stored one
    rep = validate_walking_trajectory(VALIDATOR.model_cache, dict(t, ground_slope=0.0), res.X, res.T, res.U,
                                      res.extras, tol=tol)
    assert rep.violations["inverse_dynamics_base_force"] > 40.0, rep.violations  # ~ m g sin(0.05)


def test_smooth_variant_stance_landing_periodicity_impact():
    pb = TalosWalkProblem(SMOOTH)
    tau = np.array([0.12, 0.2, 0.05, 0.6, 1.0, 1.08, 0.93, 6.0])
    res = pb.build().solve(tau)
    t = pb.task_space.as_dict(tau)
    assert res.outcome in ("solved", "acceptable"), res.status
    assert t["T_min"] - 1e-6 <= res.T <= t["T_max"] + 1e-6
    assert np.abs(res.X[0, 12:]).max() > 0.05  # periodic gait: not starting at rest
    model = load_talos_legs(t["thigh_scale"], t["shank_scale"], t["payload_mass"])
    data = model.createData()
    lf, rf = model.getFrameId(LEFT_SOLE_FRAME), model.getFrameId(RIGHT_SOLE_FRAME)
    X = res.X
    for k in range(0, 50, 7):  # stored base pose keeps the left sole at the origin, flat
        q = np.concatenate([res.extras["base_q"][k], X[k, :12]])
        pin.framesForwardKinematics(model, data, q)
        assert np.abs(data.oMf[lf].translation).max() < 1e-6
    q = np.concatenate([res.extras["base_q"][-1], X[-1, :12]])
    pin.framesForwardKinematics(model, data, q)
    assert np.abs(data.oMf[rf].translation - [t["step_length"], -t["step_width"], 0.0]).max() < 1e-5
    F = res.extras["stance_wrench"]
    m = pb.opts["cop_margin"]
    assert np.all(np.abs(-F[:, 4] / F[:, 2]) <= SOLE_HALF_LENGTH - m + 1e-3)
    assert np.all(np.abs(F[:, 3] / F[:, 2]) <= SOLE_HALF_WIDTH - m + 1e-3)
    split = cost_split(res.extras["cost_terms"])
    assert split["posture_reg"] > 0.2 * res.cost and split["impact_loss"] == 0.0  # the earlier cost
    assert np.abs(mirror_joints(X[-1, :12]) - X[0, :12]).max() < 1e-6
    rep = validate_walking_trajectory(VALIDATOR.model_cache, t, res.X, res.T, res.U, res.extras,
                                      tol=VALIDATOR.tolerances(SMOOTH, TOL8_TRAPEZOIDAL))
    assert rep.passed, rep.summary()


def test_ik_initial_guess_is_a_geometric_step():
    """'ik' cold start: the swing sole on the task's footprints, the stance sole at the origin."""
    pb = TalosWalkProblem({**CONFIG, "initial_guess": "ik"})
    t, tau = _centre(pb, step_height=0.04)
    q = pb.split_numeric(pb.initial_guess(tau))["q"]
    wm = VALIDATOR.model_cache.get(**morphology(t))
    from gtl_pipeline.robots.legs_model import base_pose_from_stance

    for k, x, z in ((0, -t["step_length"], -0.04), (-1, t["step_length"], 0.04)):
        qf = wm.full_q(base_pose_from_stance(wm, q[:, k]), q[:, k])
        pin.framesForwardKinematics(wm.model, wm.data, qf)
        np.testing.assert_allclose(wm.data.oMf[wm.right].translation, [x, -t["step_width"], z], atol=1e-6)
    with pytest.raises(ConfigError, match="problem.initial_guess"):
        TalosWalkProblem({**CONFIG, "initial_guess": "zeros"})


def test_worker_multistart_keeps_the_best_and_records_the_spread(tmp_path):
    """An original shard of a problem with `multistart`: each task from k starts (the second task has
    the first one's optimum as its neighbour start), the best cost kept, the spread in ms_* columns,
    read back from Parquet; the 'infeasible' outcome is a storable one."""
    from storage import OUTCOMES, ShardMeta, TaskBatch, read_trajectory_shard, write_task_shard
    from workers.solve_shard import solve_shard

    cfg = {**CONFIG, "multistart": {"k": 3}}
    pb = TalosWalkProblem(cfg)
    _, c = _centre(pb)
    tau = np.stack([c, c + 0.02 * (pb.task_space.high - pb.task_space.low)])
    meta = ShardMeta(**pb.describe(), iteration=0)
    task = write_task_shard(tmp_path / "tasks.parquet", meta, TaskBatch(task_id=[0, 1], iteration=0, tau=tau))
    rep = solve_shard(task, tmp_path / "out.parquet", cfg, write_mcap=False)
    assert rep.rows == 2 and "infeasible" in OUTCOMES
    m, b = read_trajectory_shard(tmp_path / "out.parquet")
    names = [f"ms_cost_{i}" for i in range(3)]
    assert set(names + ["ms_starts", "ms_converged", "ms_distinct", "ms_first_gap"]) <= set(m.scalar_names)
    assert np.all(b.scalars["ms_starts"] == 3) and b.converged.all()
    costs = np.stack([b.scalars[n] for n in names], axis=1)
    np.testing.assert_allclose(b.cost, np.nanmin(costs, axis=1), rtol=1e-12)  # the target is the best of k
    assert np.all(b.scalars["ms_distinct"] >= 1) and np.all(b.start == "cold")
    g = b.scalars["ms_first_gap"]
    assert np.all(g[np.isfinite(g)] >= -1e-12)  # the first start never beats the kept optimum


def _interpolant_dynamics(wm, V, k, h, fr):
    """Pinocchio's view of the interpolant at fraction fr of interval k: full q, joint torques and the
    stance wrench of the whole-body inverse dynamics (the base from the stance foot), as the validator has them."""
    from gtl_pipeline.problems.schemes import get_scheme
    from gtl_pipeline.robots.legs_model import base_pose_from_stance
    from tests.walking_reference import contact_split

    qm, vm, am = (np.asarray(x, float).ravel() for x in get_scheme("linear_acceleration").interp(
        V["q"][:, k], V["v"][:, k], V["a"][:, k], V["q"][:, k + 1], V["v"][:, k + 1], V["a"][:, k + 1], h, fr))
    qf = wm.full_q(base_pose_from_stance(wm, qm), qm)
    J = pin.computeFrameJacobian(wm.model, wm.data, qf, wm.left, pin.LOCAL)
    vf = wm.full_v(-np.linalg.solve(J[:, :6], J[:, wm.idx_v] @ vm), vm)
    pin.forwardKinematics(wm.model, wm.data, qf, vf, np.zeros(wm.model.nv))
    drift = pin.getFrameAcceleration(wm.model, wm.data, wm.left, pin.LOCAL).vector
    af = wm.full_v(-np.linalg.solve(J[:, :6], J[:, wm.idx_v] @ am + drift), am)
    u, f = contact_split(wm, qf, vf, af)
    return qf, u, f


def _rows_by_group(tr, names):
    rows = {n: [] for n in names}
    for n, a, b in tr.constraint_groups:
        if n in rows:
            rows[n].append((a, b))
    return rows


def test_midpoint_torque_and_wrench_rows_are_the_validators_inverse_dynamics():
    """interior_torque / interior_wrench: at each interval midpoint the NLP bounds the torques and the
    stance wrench of the interpolant's whole-body inverse dynamics, the quantities the validator
    checks between knots (recomputed here with Pinocchio from q, v, a of the interpolant)."""
    cfg = {**CONFIG, "knots": 4, "solver": {"codegen": "off"}}
    pb = TalosWalkProblem(cfg)
    assert pb.opts["interior_torque"] and pb.opts["interior_wrench"]  # the energy preset
    t, tau = _centre(pb, ground_slope=0.0)
    tr = pb.transcribe()
    groups = {n: (a, b) for n, a, b in tr.constraint_groups if n.endswith("_midpoint")}
    rows = _rows_by_group(tr, ("torque_limit_midpoint", "wrench_midpoint"))
    assert len(rows["torque_limit_midpoint"]) == pb.N and all(b - a == 12 for a, b in rows["torque_limit_midpoint"])
    w0 = pb.initial_guess(tau, kind="ik")  # moving joints: nonzero v and a at the midpoints
    g = np.asarray(ca.Function("g", [tr.w, tr.tau], [tr.g])(w0, tau)).ravel()
    V = pb.split_numeric(w0)
    wm = VALIDATOR.model_cache.get(**morphology(t))
    wm.model.gravity = pin.Motion(np.array([0.0, 0.0, -talos.GRAVITY]), np.zeros(3))
    h = t["duration"] / pb.N
    lim = talos.joint_limits()["tau_max"]
    for k, ((a, b), (c, d)) in enumerate(zip(rows["torque_limit_midpoint"], rows["wrench_midpoint"])):
        _, u, f = _interpolant_dynamics(wm, V, k, h, 0.5)
        assert np.abs(u).max() > 1.0  # a real load, not zeros
        np.testing.assert_allclose(g[a:b], u, atol=1e-6 * np.abs(u).max())
        # the wrench rows: friction, CoP, yaw (>= 0) of that wrench
        np.testing.assert_allclose(g[c:d], np.asarray(pb.wrench_constraints(ca.DM(f))).ravel(), atol=1e-6 * np.abs(f).max())
    # the rows' bounds are the torque limits with the NLP's margin
    _, _, lbg, ubg = tr.bounds(tau)
    a, b = rows["torque_limit_midpoint"][0]
    np.testing.assert_allclose(ubg[a:b], lim * pb.opts["limit_margin"])
    assert "torque_limit_midpoint" in groups
    # off: no such rows
    off = TalosWalkProblem({**cfg, "interior_torque": False}).transcribe()
    assert not any(n == "torque_limit_midpoint" for n, _, _ in off.constraint_groups)


def test_interior_rows_at_listed_fractions_are_the_validators_quantities():
    """interior_points / interior_torque as lists of fractions: the path rows (clearance) and the torque
    rows hold at those points of every interval, "<row>_interior" off the midpoint, and are Pinocchio's
    swing-sole height minus the clearance profile and the inverse-dynamics torques there."""
    from gtl_pipeline.problems.talos_walk.validator import frame_placements

    cfg = {**CONFIG, "knots": 4, "solver": {"codegen": "off"}, "interior_points": [0.25, 0.5, 0.75],
           "interior_torque": [0.3, 0.5], "interior_wrench": False}
    pb = TalosWalkProblem(cfg)
    t, tau = _centre(pb, ground_slope=0.0)
    tr = pb.transcribe()
    rows = _rows_by_group(tr, ("clearance_interior", "clearance_midpoint", "torque_limit_interior",
                               "torque_limit_midpoint", "wrench_midpoint"))
    assert [len(rows[n]) for n in rows] == [2 * pb.N, pb.N, pb.N, pb.N, 0]
    w0 = pb.initial_guess(tau, kind="ik")
    g = np.asarray(ca.Function("g", [tr.w, tr.tau], [tr.g])(w0, tau)).ravel()
    V = pb.split_numeric(w0)
    wm = VALIDATOR.model_cache.get(**morphology(t))
    wm.model.gravity = pin.Motion(np.array([0.0, 0.0, -talos.GRAVITY]), np.zeros(3))
    h = t["duration"] / pb.N
    for k in range(pb.N):
        for fr, (a, b) in zip((0.25, 0.75), rows["clearance_interior"][2 * k:2 * k + 2]):
            qf, _, _ = _interpolant_dynamics(wm, V, k, h, fr)
            z = frame_placements(wm, qf[None, :], wm.right)[0].translation[2]
            _, req = swing_profile(np.array([(k + fr) / pb.N]), t["clearance"], t["step_height"], t["apex_timing"])
            np.testing.assert_allclose(g[a:b], z - req, atol=1e-9)
        a, b = rows["torque_limit_interior"][k]
        _, u, _ = _interpolant_dynamics(wm, V, k, h, 0.3)
        np.testing.assert_allclose(g[a:b], u, atol=1e-6 * np.abs(u).max())
    for bad in ([0.5, 0.25], [0.0, 0.5], [], "yes", [0.5, 1.0]):
        with pytest.raises(ConfigError, match="problem.interior_points"):
            TalosWalkProblem({**cfg, "interior_points": bad})


@pytest.mark.parametrize("apex", [0.3, 0.5, 0.7])
def test_rational_apex_warp_peaks_at_apex_and_starts_like_s_squared(apex):
    """apex_warp 'rational': the clearance profile peaks (height c) at apex_timing, as 'power' does, equals
    'power' at apex 1/2, and rises as O(s^2) after lift-off (a sole leaving the ground at rest can follow
    it) where 'power' rises as s^(2 gamma) for apex < 1/2. numpy and CasADi give the same numbers."""
    c, h = 0.06, 0.02
    s = np.linspace(0.0, 1.0, 2001)
    for warp in ("power", "rational"):
        line, req = swing_profile(s, c, h, apex, warp)
        k = int(np.argmax(req - line))
        assert abs(s[k] - apex) < 1e-3 and abs((req - line)[k] - c) < 1e-6
        sym = [float(swing_profile(float(x), c, h, ca.SX(apex), warp)[1]) for x in (0.1, 0.37, 0.9)]
        np.testing.assert_allclose(sym, swing_profile(np.array([0.1, 0.37, 0.9]), c, h, apex, warp)[1], rtol=1e-12)
    tiny = np.array([1e-4, 1e-3])
    ratio = {w: (swing_profile(tiny, c, 0.0, apex, w)[1] / tiny ** 2) for w in ("power", "rational")}
    assert ratio["rational"][0] == pytest.approx(ratio["rational"][1], rel=0.05)  # ~ const * s^2
    if apex < 0.5:
        assert ratio["power"][0] > 3 * ratio["power"][1]  # steeper than s^2: unbounded acceleration
    if apex == 0.5:
        np.testing.assert_allclose(swing_profile(s, c, h, apex, "rational")[1], swing_profile(s, c, h, apex, "power")[1],
                                   atol=1e-12)
    with pytest.raises(ValueError, match="warp"):
        swing_profile(s, c, h, apex, "cubic")


def test_apex_warp_reaches_the_nlp_and_the_validator():
    """The option goes to the NLP's clearance rows and to the validator's profile (WalkingValidator.tolerances)."""
    with pytest.raises(ConfigError, match="problem.apex_warp"):
        TalosWalkProblem({**CONFIG, "apex_warp": "cubic"})
    assert VALIDATOR.tolerances({**CONFIG, "apex_warp": "rational"}).apex_warp == "rational"
    assert VALIDATOR.tolerances(CONFIG).apex_warp == "power"
    cfg = {**CONFIG, "knots": 4, "solver": {"codegen": "off"}}
    rows, w0 = {}, None
    for warp in ("power", "rational"):
        pb = TalosWalkProblem({**cfg, "apex_warp": warp})
        t, tau = _centre(pb, apex_timing=0.3)
        w0 = pb.initial_guess(tau, kind="ik") if w0 is None else w0  # one trajectory for both
        tr = pb.transcribe()
        g = np.asarray(ca.Function("g", [tr.w, tr.tau], [tr.g])(w0, tau)).ravel()
        rows[warp] = np.array([g[a] for n, a, b in tr.constraint_groups if n == "clearance_midpoint"])
        s = (np.arange(pb.N) + 0.5) / pb.N
        height = rows[warp] + swing_profile(s, t["clearance"], t["step_height"], 0.3, warp)[1]
        rows[warp + "_height"] = height
    # the same swing sole, a different required height: the rows differ by the two profiles' difference
    np.testing.assert_allclose(rows["power_height"], rows["rational_height"], atol=1e-9)
    assert np.abs(rows["power"] - rows["rational"]).max() > 1e-3


def test_pelvis_roll_rows_are_the_lateral_lean_the_validator_checks():
    """max_pelvis_roll: at every knot and listed interior point the NLP bounds the lateral (world y)
    component of the pelvis z axis by sin(max_pelvis_roll), the lean the validator measures from the
    stance foot with Pinocchio; unset (the default), the NLP has no such rows and the validator no check."""
    from gtl_pipeline.problems.schemes import get_scheme
    from gtl_pipeline.robots.legs_model import base_pose_from_stance

    fr = [0.25, 0.5, 0.75]
    cfg = {**CONFIG, "knots": 4, "solver": {"codegen": "off"}, "max_pelvis_roll": 0.1, "interior_points": fr}
    pb = TalosWalkProblem(cfg)
    t, tau = _centre(pb, ground_slope=0.0, pelvis_sway=0.05)
    tr = pb.transcribe()
    rows = _rows_by_group(tr, ("pelvis_roll", "pelvis_roll_interior", "pelvis_roll_midpoint"))
    assert len(rows["pelvis_roll"]) == pb.N + 1
    assert len(rows["pelvis_roll_interior"]) + len(rows["pelvis_roll_midpoint"]) == pb.N * len(fr)
    w0 = pb.initial_guess(tau, kind="ik")
    V = pb.split_numeric(w0)
    rng = np.random.default_rng(0)
    V["q"] = V["q"] + 0.1 * rng.standard_normal(V["q"].shape)  # a lean of either sign at every point
    w = np.asarray(w0, float).copy()
    P = pb.PER_KNOT
    for k in range(pb.N + 1):
        w[k * P:k * P + 12] = V["q"][:, k]
    g = np.asarray(ca.Function("g", [tr.w, tr.tau], [tr.g])(w, tau)).ravel()
    wm = VALIDATOR.model_cache.get(**morphology(t))

    def lean(qj):
        R = pin.XYZQUATToSE3(base_pose_from_stance(wm, np.asarray(qj, float).ravel())).rotation
        return R[1, 2]

    for k, (a, b) in enumerate(rows["pelvis_roll"]):
        assert b - a == 1
        assert g[a] == pytest.approx(lean(V["q"][:, k]), abs=1e-9)
    h = t["duration"] / pb.N
    interior = sorted(rows["pelvis_roll_interior"] + rows["pelvis_roll_midpoint"])
    for (a, _), (k, f) in zip(interior, [(k, f) for k in range(pb.N) for f in fr]):
        qm = get_scheme("linear_acceleration").interp(V["q"][:, k], V["v"][:, k], V["a"][:, k],
                                                      V["q"][:, k + 1], V["v"][:, k + 1], V["a"][:, k + 1], h, f)[0]
        assert g[a] == pytest.approx(lean(qm), abs=1e-9)
    assert max(abs(g[a]) for a, _ in rows["pelvis_roll"]) > np.sin(0.1)  # the perturbed q leans past the bound
    _, _, lbg, ubg = tr.bounds(tau)
    a, _ = rows["pelvis_roll"][0]
    assert (lbg[a], ubg[a]) == pytest.approx((-np.sin(0.1), np.sin(0.1)))
    # the validator: the same lean, checked where the problem bounds it
    X = np.zeros((pb.N + 1, 24))
    X[:, :12] = V["q"].T
    rolls = [abs(lean(q)) for q in V["q"].T]
    tol = VALIDATOR.tolerances(cfg)
    assert tol.max_pelvis_roll == pytest.approx(0.1)
    rep = validate_walking_trajectory(VALIDATOR.model_cache, t, X, t["duration"], tol=tol)
    assert rep.details["max_pelvis_roll"] == pytest.approx(np.arcsin(max(rolls)), abs=1e-9)
    assert "pelvis_roll" in rep.failed_checks
    off = TalosWalkProblem(CONFIG)
    assert not any(n.startswith("pelvis_roll") for n, _, _ in off.transcribe().constraint_groups)
    assert VALIDATOR.tolerances(CONFIG).max_pelvis_roll is None
    assert "pelvis_roll" not in validate_walking_trajectory(VALIDATOR.model_cache, t, X, t["duration"],
                                                            tol=VALIDATOR.tolerances(CONFIG)).failed_checks
    with pytest.raises(ConfigError):
        TalosWalkProblem({**CONFIG, "max_pelvis_roll": -0.1})
