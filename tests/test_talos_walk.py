"""A short solve of a reduced-size walking problem, checked with Pinocchio (not the CasADi code)."""
import numpy as np
import pinocchio as pin
import pytest

from gtl_pipeline.config import ConfigError
from gtl_pipeline.problems.talos_walk import TalosWalkProblem
from gtl_pipeline.robots import (
    LEFT_SOLE_FRAME, RIGHT_SOLE_FRAME, SOLE_HALF_LENGTH, SOLE_HALF_WIDTH, load_talos_legs, mirror_joints,
)

CONFIG = {"name": "talos_walk", "knots": 8, "L_T": 50}


def test_config_errors():
    with pytest.raises(ConfigError, match="problem.bogus"):
        TalosWalkProblem({**CONFIG, "bogus": 1})
    with pytest.raises(ConfigError, match="problem.task_space.step_length"):
        TalosWalkProblem({**CONFIG, "task_space": {"step_length": [0.2, 0.1]}})
    with pytest.raises(ConfigError, match="problem.task_space.T_min"):
        TalosWalkProblem({**CONFIG, "task_space": {"T_min": [0.6, 0.9], "T_max": [0.8, 1.0]}})
    with pytest.raises(ConfigError, match="problem.knots"):
        TalosWalkProblem({**CONFIG, "knots": 2})
    pb = TalosWalkProblem(CONFIG)
    assert pb.task_space.m >= 7 and len(pb.state_names) == 24 and pb.state_names[12] == "leg_left_1_joint_vel"


@pytest.fixture(scope="module")
def solved():
    pb = TalosWalkProblem(CONFIG)
    solver = pb.build()
    tau = np.array([0.12, 0.2, 0.05, 0.6, 1.0, 1.08, 0.93, 6.0])
    assert pb.task_space.names == ["step_length", "step_width", "clearance", "T_min", "T_max",
                                   "thigh_scale", "shank_scale", "payload_mass"]
    res = solver.solve(tau)
    return pb, solver, pb.task_space.as_dict(tau), res


def test_converges(solved):
    pb, solver, t, res = solved
    assert res.outcome in ("solved", "acceptable"), res.status
    assert res.X.shape == (50, 24) and res.U.shape == (50, 12)
    assert res.extras["base_q"].shape == (50, 7) and res.extras["stance_wrench"].shape == (50, 6)
    assert t["T_min"] - 1e-6 <= res.T <= t["T_max"] + 1e-6
    assert np.abs(res.X[0, 12:]).max() > 0.05  # periodic gait: not starting at rest


def _full(model, data, qj, vj=None):
    """Base pose putting the left sole at the origin; base velocity keeping it still."""
    q = np.concatenate([[0, 0, 0, 0, 0, 0, 1.0], qj])
    pin.framesForwardKinematics(model, data, q)
    q[:7] = pin.SE3ToXYZQUAT(data.oMf[model.getFrameId(LEFT_SOLE_FRAME)].inverse())
    if vj is None:
        return q
    J = pin.computeFrameJacobian(model, data, q, model.getFrameId(LEFT_SOLE_FRAME), pin.LOCAL)
    return q, np.concatenate([-np.linalg.solve(J[:, :6], J[:, 6:] @ vj), vj])


def test_stance_landing_periodicity_impact(solved):
    pb, solver, t, res = solved
    model = load_talos_legs(t["thigh_scale"], t["shank_scale"], t["payload_mass"])
    data = model.createData()
    lf, rf = model.getFrameId(LEFT_SOLE_FRAME), model.getFrameId(RIGHT_SOLE_FRAME)
    X = res.X
    # stored base pose keeps the left sole at the origin, flat
    for k in range(0, 50, 7):
        q = np.concatenate([res.extras["base_q"][k], X[k, :12]])
        pin.framesForwardKinematics(model, data, q)
        assert np.abs(data.oMf[lf].translation).max() < 1e-6
        assert np.abs(data.oMf[lf].rotation - np.eye(3)).max() < 1e-6
    # right foot: lifts from (-L, -W, 0), lands flat at (+L, -W, 0), clears the ground mid-step
    for k, x in ((0, -t["step_length"]), (-1, t["step_length"])):
        pin.framesForwardKinematics(model, data, _full(model, data, X[k, :12]))
        M = data.oMf[rf]
        assert np.abs(M.translation - [x, -t["step_width"], 0.0]).max() < 1e-5
        assert np.abs(M.rotation - np.eye(3)).max() < 1e-5
    z = []
    for k in range(50):
        pin.framesForwardKinematics(model, data, _full(model, data, X[k, :12]))
        z.append(data.oMf[rf].translation[2])
    assert np.interp(res.T / 2, np.linspace(0, res.T, 50), z) >= t["clearance"] - 2e-3
    assert min(z) > -1e-3
    # stance wrench: unilateral, friction pyramid, CoP in the sole
    F = res.extras["stance_wrench"]
    mu, m = pb.opts["friction_mu"], pb.opts["cop_margin"]
    assert F[:, 2].min() >= pb.opts["min_normal_force"] - 1.0
    assert np.all(np.abs(F[:, :2]).max(1) <= mu * F[:, 2] + 1.0)
    assert np.all(np.abs(-F[:, 4] / F[:, 2]) <= SOLE_HALF_LENGTH - m + 1e-3)
    assert np.all(np.abs(F[:, 3] / F[:, 2]) <= SOLE_HALF_WIDTH - m + 1e-3)
    # the stored torques and wrench satisfy the whole-body dynamics (within an interval, where the
    # interpolant's acceleration is the constant slope of the velocity samples)
    h = res.T / 49
    k = 3
    q, v = _full(model, data, X[k, :12], X[k, 12:])
    a_j = (X[k + 1, 12:] - X[k, 12:]) / h  # samples 3 and 4 lie in the same interval
    J = pin.computeFrameJacobian(model, data, q, lf, pin.LOCAL)
    pin.forwardKinematics(model, data, q, v, np.zeros(18))
    drift = pin.getFrameAcceleration(model, data, lf, pin.LOCAL).vector
    a = np.concatenate([-np.linalg.solve(J[:, :6], J[:, 6:] @ a_j + drift), a_j])
    rhs = pin.rnea(model, data, q, v, a)
    assert np.abs(rhs - np.concatenate([np.zeros(6), res.U[k]]) - J.T @ F[k]).max() < 1e-3
    # plastic impact of the right foot, solved with Pinocchio (CRBA + Jacobian)
    q, vm = _full(model, data, X[-1, :12], X[-1, 12:])
    Mm = pin.crba(model, data, q)
    Mm = np.triu(Mm) + np.triu(Mm, 1).T
    Jr = pin.computeFrameJacobian(model, data, q, rf, pin.LOCAL)
    K = np.block([[Mm, -Jr.T], [Jr, np.zeros((6, 6))]])
    sol = np.linalg.solve(K, np.concatenate([Mm @ vm, np.zeros(6)]))
    vp, impulse = sol[:18], sol[18:]
    assert impulse[2] >= -1e-6  # non-negative normal impulse
    # periodicity: mirrored post-impact state = initial state
    qm, vpm = mirror_joints(X[-1, :12], vp[6:])
    assert np.abs(qm - X[0, :12]).max() < 1e-6
    assert np.abs(vpm - X[0, 12:]).max() < 1e-5
