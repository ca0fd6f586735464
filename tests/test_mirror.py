"""Left/right mirror map of Talos' legs."""
import casadi as ca
import numpy as np
import pinocchio as pin

from gtl_pipeline.robots import LEFT_SOLE_FRAME, RIGHT_SOLE_FRAME, load_talos_legs, mirror_full, mirror_joints
from gtl_pipeline.robots.mirror import mirror_joints_casadi

S = np.diag([1.0, -1.0, 1.0])


def test_involution_and_casadi():
    rng = np.random.default_rng(0)
    q, v = rng.normal(size=12), rng.normal(size=12)
    qm, vm = mirror_joints(q, v)
    q2, v2 = mirror_joints(qm, vm)
    assert np.allclose(q2, q) and np.allclose(v2, v)
    assert np.allclose(qm[:6], q[6:] * [-1, -1, 1, 1, 1, -1])
    x = ca.SX.sym("x", 12)
    f = ca.Function("m", [x], [mirror_joints_casadi(x)])
    assert np.allclose(np.array(f(q)).ravel(), qm)
    q19 = pin.randomConfiguration(load_talos_legs(), -np.ones(19), np.ones(19))
    qq, vv = mirror_full(q19, rng.normal(size=18))
    assert np.allclose(mirror_full(qq), q19)


def test_joint_limits_are_mirror_symmetric():
    m = load_talos_legs()
    lo, hi = m.lowerPositionLimit[7:], m.upperPositionLimit[7:]
    mlo, mhi = mirror_joints(lo), mirror_joints(hi)
    assert np.allclose(np.minimum(mlo, mhi), lo) and np.allclose(np.maximum(mlo, mhi), hi)


def test_kinematic_symmetry():
    """Right sole pose of the mirrored configuration = mirror of the left sole pose (and the base
    mirrored accordingly), for default and scaled morphology."""
    rng = np.random.default_rng(1)
    for morph in [(1.0, 1.0, 0.0), (1.1, 0.9, 8.0)]:
        model = load_talos_legs(*morph)
        data = model.createData()
        lf, rf = model.getFrameId(LEFT_SOLE_FRAME), model.getFrameId(RIGHT_SOLE_FRAME)
        for _ in range(5):
            q = pin.randomConfiguration(model, -np.ones(19), np.ones(19))
            qm = mirror_full(q)
            pin.framesForwardKinematics(model, data, q)
            L, R = data.oMf[lf].copy(), data.oMf[rf].copy()
            pin.framesForwardKinematics(model, data, qm)
            Lm, Rm = data.oMf[lf], data.oMf[rf]
            for A, B in ((L, Rm), (R, Lm)):
                assert np.abs(S @ A.rotation @ S - B.rotation).max() < 1e-12
                assert np.abs(S @ A.translation - B.translation).max() < 1e-12
