"""The walking NLP in stage order (problems/talos_walk/stages.py) and the fatrop backend that solves it:
every row and Hessian entry in one stage, the same optimum as the transcription's NLP, the maps of
bounds, starts and multipliers between the two."""
import casadi as ca
import numpy as np
import pytest

from gtl_pipeline.checks import ConfigError
from gtl_pipeline.problems.talos_walk import TalosWalkProblem

WALK = {"name": "talos_walk", "knots": 8, "L_T": 50}


@pytest.fixture(scope="module")
def staged():
    pb = TalosWalkProblem(WALK)
    tr = pb.transcribe()
    return pb, tr, pb.stage_form(tr)


def _stage_of_columns(st):
    starts = np.cumsum([0] + [a + b for a, b in zip(st.nx, st.nu)])
    return np.searchsorted(starts, np.arange(st.n_y), side="right") - 1, starts


def test_every_row_and_hessian_entry_lives_in_one_stage(staged):
    pb, tr, st = staged
    sp = [k.derivatives()[3:5] for k in (g.kind for g in st.nlp.groups)]  # (Jacobian, Hessian) per kind, SX
    spJ, _ = st.nlp._assembly("jac", sp)
    spH, _ = st.nlp._assembly("hess", sp)
    col_stage, starts = _stage_of_columns(st)
    r, c = (np.asarray(v) for v in spH.get_triplet())
    assert (col_stage[r] == col_stage[c]).all()
    row_stage, is_dyn, o = np.zeros(st.nlp.n_g, int), np.zeros(st.nlp.n_g, bool), 0
    for k in range(len(st.nx)):
        nd = st.nx[k + 1] if k + 1 < len(st.nx) else 0
        row_stage[o:o + nd + st.ng[k]], is_dyn[o:o + nd] = k, True
        o += nd + st.ng[k]
    assert o == st.nlp.n_g
    r, c = (np.asarray(v) for v in spJ.get_triplet())
    nxt = is_dyn[r] & (col_stage[c] == row_stage[r] + 1)
    assert ((col_stage[c] == row_stage[r]) | nxt).all()
    # x_k+1 enters its dynamics row on the diagonal only (fatrop's x_k+1 - F(x_k, u_k))
    dyn_rows = np.flatnonzero(is_dyn)
    first_dyn = {k: dyn_rows[row_stage[dyn_rows] == k][0] for k in range(len(st.nx) - 1)}
    assert all(c_ - starts[row_stage[r_] + 1] == r_ - first_dyn[row_stage[r_]] for r_, c_ in zip(r[nxt], c[nxt]))


def test_lift_bounds_and_multipliers_map_both_ways(staged):
    pb, tr, st = staged
    ts = pb.task_space
    tau = 0.5 * (ts.low + ts.high)
    w = pb.initial_guess(tau)
    y = st.lift(w, tau)
    np.testing.assert_array_equal(st.to_w(y), w)
    lby, uby, lbg, ubg = st.bounds(tau)
    lbw, ubw, lbg_w, ubg_w = tr.bounds(tau)
    np.testing.assert_array_equal(st.to_w(lby), lbw)
    assert np.isinf(np.delete(lby, st.w_index)).all()  # the new states are free
    rng = np.random.default_rng(0)
    lam_g_w, lam_x_w = rng.standard_normal(len(lbg_w)), rng.standard_normal(len(lbw))
    back = st.lam_from_stage(*st.lam_to_stage(lam_g_w, lam_x_w), len(lbg_w))
    np.testing.assert_array_equal(back[0], lam_g_w)
    np.testing.assert_array_equal(back[1], lam_x_w)
    released = np.array(lbg_w, float, copy=True)
    released[[i for i, n in enumerate(tr.blocks.row_names) if n == "collocation"][0]] = -1.0
    with pytest.raises(ValueError, match="collocation"):
        st.bounds(tau, (lbw, ubw, released, ubg_w))


def test_legacy_gait_has_no_stage_form_and_fatrop_says_so():
    pb = TalosWalkProblem({"name": "talos_walk", "knots": 4, "L_T": 20, "variant": "smooth",
                           "solver": {"backend": "fatrop", "codegen": "off"}})
    with pytest.raises(ConfigError, match="stage order"):
        pb.build()


@pytest.mark.slow
def test_fatrop_on_the_stage_form_reaches_the_ipopt_optimum():
    ipopt = TalosWalkProblem({**WALK, "solver": {"codegen": "on"}}).build()
    fatrop = TalosWalkProblem({**WALK, "solver": {"backend": "fatrop", "codegen": "on", "options": {}}}).build()
    assert fatrop.mode == "compiled" and fatrop.size["stages"] == WALK["knots"] + 1
    ts = ipopt.problem.task_space
    tau = 0.5 * (ts.low + ts.high)  # the centre converges at 8 knots (test_solver_layer.py)
    a, b = ipopt.solve(tau), fatrop.solve(tau)
    assert a.success and b.success, (a.status, b.status)
    # fatrop ends here at its acceptable level (1e-4): its regularisation grows near the optimum
    assert abs(b.cost / a.cost - 1) < 1e-4
    assert np.abs(a.X[:, :12] - b.X[:, :12]).max() < 5e-3
    # the returned multipliers are the transcription's rows: a warm start of Ipopt from fatrop's iterate
    warm = ipopt.solve(tau, warm=b, warm_duals=True)
    assert warm.success and warm.iterations < a.iterations
    # guided from the optimum's samples: the stage form's samples are the transcription's
    g = fatrop.solve(tau, Z_X=a.X, Z_T=a.T, rho=1.0, x0=a.w)
    assert g.success and g.guide_distance < 1e-6
