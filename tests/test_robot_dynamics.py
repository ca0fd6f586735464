"""CasADi translation of the Talos legs model vs Pinocchio (default and scaled morphology, and the
coupled patient-exoskeleton model at both ends of the height and weight ranges)."""
import casadi as ca
import numpy as np
import pinocchio as pin
import pytest

from gtl_pipeline.robots import (
    LEFT_SOLE_FRAME, LEG_JOINT_NAMES, RIGHT_SOLE_FRAME, SOLE_HALF_LENGTH, SOLE_HALF_WIDTH, load_talos_legs,
)
from gtl_pipeline.robots import talos
from gtl_pipeline.robots.casadi_dynamics import SymbolicModel

TOL = 1e-9
MORPHS = [(1.0, 1.0, 0.0), (1.12, 0.88, 7.5), (0.9, 1.1, 15.0)]
# (height, weight, thigh_length, shank_length): the ends of the declared task space (problem.py)
PATIENTS = [(1.50, 45.0, 0.32, 0.27), (1.95, 100.0, 0.44, 0.38), (1.50, 100.0, 0.44, 0.27), (1.95, 45.0, 0.32, 0.38)]


def _patient(H, W, tl, sl):
    """(keywords of load_talos_legs, the 11-entry CasADi morphology) of a patient."""
    kw = talos.patient_morphology(H, W, tl, sl)
    return kw, (kw["thigh_scale"], kw["shank_scale"], 0.0, *kw["upper_body"], H, W)


def _functions(n):
    sm = SymbolicModel()
    q, v, a = ca.SX.sym("q", 19), ca.SX.sym("v", 18), ca.SX.sym("a", 18)
    mo, wl, wr = ca.SX.sym("m", n), ca.SX.sym("wl", 6), ca.SX.sym("wr", 6)
    tau = sm.rnea(q, v, a, mo, fext={LEFT_SOLE_FRAME: wl, RIGHT_SOLE_FRAME: wr})
    out = [tau]
    for fr in (LEFT_SOLE_FRAME, RIGHT_SOLE_FRAME, "leg_left_4_joint"):
        R, p = sm.frame_placement(q, fr, mo)
        out += [R, p, sm.frame_jacobian(q, fr, mo), sm.frame_jacobian(q, fr, mo, reference="LOCAL_WORLD_ALIGNED")]
    out.append(sm.com(q, mo))
    fp = sm.forward_pass(q, v, a, mo, gravity=False)
    out += list(sm.frame_motion(fp, LEFT_SOLE_FRAME))
    return sm, ca.Function("all", [q, v, a, mo, wl, wr], out)


@pytest.fixture(scope="module")
def sym():
    return _functions(3)


@pytest.fixture(scope="module")
def sym_patient():
    return _functions(11)


def _random_state(model, rng):
    q = pin.randomConfiguration(model, -np.ones(model.nq), np.ones(model.nq))
    return q, rng.normal(size=model.nv), rng.normal(size=model.nv)


def test_model_structure():
    m = load_talos_legs()
    assert (m.nq, m.nv) == (19, 18)
    assert list(m.names[2:]) == LEG_JOINT_NAMES
    assert abs(sum(I.mass for I in m.inertias) - 90.272192) < 1e-6
    assert m.existFrame(LEFT_SOLE_FRAME) and m.existFrame(RIGHT_SOLE_FRAME)
    patch = talos.sole_patch_from_mesh()
    assert patch["x_max"] >= SOLE_HALF_LENGTH - 1e-3 and patch["x_min"] <= -SOLE_HALF_LENGTH
    assert patch["y_max"] >= SOLE_HALF_WIDTH - 1e-3 and patch["y_min"] <= -SOLE_HALF_WIDTH + 1e-3
    m2 = load_talos_legs(1.0, 1.0, 10.0)
    assert abs(sum(I.mass for I in m2.inertias) - 100.272192) < 1e-6


@pytest.mark.parametrize("morph", MORPHS)
def test_against_pinocchio(sym, morph):
    _compare(sym[1], load_talos_legs(*morph), morph, np.random.default_rng(int(morph[2] * 10)))


@pytest.mark.parametrize("patient", PATIENTS)
def test_patient_model_against_pinocchio(sym_patient, patient):
    """The coupled model (stretched links, the patient's HAT and legs) at the corners of the ranges."""
    kw, m11 = _patient(*patient)
    model = load_talos_legs(**kw)
    _compare(sym_patient[1], model, m11, np.random.default_rng(7))
    mass = np.asarray(sym_patient[0].total_mass(ca.DM(m11))).item()
    assert mass == pytest.approx(sum(I.mass for I in model.inertias), abs=1e-9)


def test_patient_model_is_the_whole_patient():
    """Whole patient mass (Winter's fractions sum to 1: HAT 0.678 + 2 x (0.100 + 0.0465 + 0.0145)),
    exoskeleton links heavier with longer segments, the patient's legs mirror-symmetric."""
    H, W = 1.75, 80.0
    for tl, sl in ((0.32, 0.27), (0.44, 0.38)):
        kw, _ = _patient(H, W, tl, sl)
        model = load_talos_legs(**kw)
        kw.pop("patient_legs")
        hat_only = load_talos_legs(**kw)
        added = sum(I.mass for I in model.inertias) - sum(I.mass for I in hat_only.inertias)
        exo_stretch = sum(hat_only.inertias[hat_only.getJointId(n)].mass * (s - 1)
                          for names, s in ((talos.THIGH_BODIES, kw["thigh_scale"]), (talos.SHANK_BODIES, kw["shank_scale"]))
                          for n in names)
        assert added == pytest.approx(2 * 0.161 * W + exo_stretch, abs=1e-9)
        assert kw["upper_body"][0] + 2 * 0.161 * W == pytest.approx(W)
    short, tall = (load_talos_legs(**_patient(H, W, tl, sl)[0]) for tl, sl in ((0.32, 0.27), (0.44, 0.38)))
    j = short.getJointId("leg_left_3_joint")
    assert tall.inertias[j].mass > short.inertias[j].mass and tall.inertias[j].inertia[0, 0] > short.inertias[j].inertia[0, 0]
    for n in ("3", "4"):  # thigh, shank: mirror images (the URDF feet are not quite: COM y -0.2 mm on both)
        Il, Ir = (short.inertias[short.getJointId(f"leg_{side}_{n}_joint")] for side in ("left", "right"))
        assert Il.mass == pytest.approx(Ir.mass) and Il.lever[1] == pytest.approx(-Ir.lever[1], abs=1e-12)


def test_motor_constants_from_effort_limits():
    K = talos.motor_constants()
    lim = talos.joint_limits()["tau_max"]
    np.testing.assert_allclose(K / lim, 10.0 / 160.0)
    assert K[3] == pytest.approx(18.75) and K[0] == pytest.approx(6.25)


def _compare(F, model, morph, rng):
    data = model.createData()
    for _ in range(5):
        q, v, a = _random_state(model, rng)
        wl, wr = rng.normal(size=6) * 100, rng.normal(size=6) * 100
        out = [np.array(o) for o in F(q, v, a, morph, wl, wr)]
        fext = [pin.Force.Zero() for _ in range(model.njoints)]
        for name, w in ((LEFT_SOLE_FRAME, wl), (RIGHT_SOLE_FRAME, wr)):
            fr = model.frames[model.getFrameId(name)]
            fext[fr.parentJoint] = fext[fr.parentJoint] + fr.placement.act(pin.Force(w))
        tau = pin.rnea(model, data, q, v, a, fext)
        assert np.abs(out[0].ravel() - tau).max() <= TOL * max(1.0, np.abs(tau).max())
        pin.framesForwardKinematics(model, data, q)
        pin.computeJointJacobians(model, data, q)
        k = 1
        for fr in (LEFT_SOLE_FRAME, RIGHT_SOLE_FRAME, "leg_left_4_joint"):
            fid = model.getFrameId(fr)
            M = data.oMf[fid]
            assert np.abs(out[k] - M.rotation).max() <= TOL
            assert np.abs(out[k + 1].ravel() - M.translation).max() <= TOL
            J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL)
            assert np.abs(out[k + 2] - J).max() <= TOL
            J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)
            assert np.abs(out[k + 3] - J).max() <= TOL
            k += 4
        assert np.abs(out[k].ravel() - pin.centerOfMass(model, data, q)).max() <= TOL
        pin.forwardKinematics(model, data, q, v, a)
        fid = model.getFrameId(LEFT_SOLE_FRAME)
        vf = pin.getFrameVelocity(model, data, fid, pin.LOCAL).vector
        af = pin.getFrameAcceleration(model, data, fid, pin.LOCAL).vector
        assert np.abs(out[k + 1].ravel() - vf).max() <= TOL
        assert np.abs(out[k + 2].ravel() - af).max() <= TOL


def test_impact_equations(sym):
    """Plastic 6D impact of the right sole: M (v+ - v-) = J^T L, J v+ = 0, solved with Pinocchio
    (CRBA + frame Jacobian); the CasADi residual (RNEA, no gravity, zero velocity) vanishes."""
    sm = sym[0]
    morph = (1.05, 0.95, 5.0)
    model = load_talos_legs(*morph)
    data = model.createData()
    rng = np.random.default_rng(3)
    q, vm, _ = _random_state(model, rng)
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    fid = model.getFrameId(RIGHT_SOLE_FRAME)
    J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL)
    K = np.block([[M, -J.T], [J, np.zeros((6, 6))]])
    sol = np.linalg.solve(K, np.concatenate([M @ vm, np.zeros(6)]))
    vp, lam = sol[:18], sol[18:]
    qs, dv, ls = ca.SX.sym("q", 19), ca.SX.sym("dv", 18), ca.SX.sym("l", 6)
    res = sm.rnea(qs, ca.DM.zeros(18), dv, morph, fext={RIGHT_SOLE_FRAME: ls}, gravity=False)
    r = np.array(ca.Function("r", [qs, dv, ls], [res])(q, vp - vm, lam)).ravel()
    assert np.abs(r).max() <= 1e-8 * max(1.0, np.abs(lam).max())
    fp = sm.forward_pass(qs, dv, ca.DM.zeros(18), morph, gravity=False)
    vf = np.array(ca.Function("v", [qs, dv], [sm.frame_motion(fp, RIGHT_SOLE_FRAME)[0]])(q, vp)).ravel()
    assert np.abs(vf).max() <= 1e-10
    # energy is lost in a plastic impact
    assert vp @ M @ vp <= vm @ M @ vm + 1e-9
