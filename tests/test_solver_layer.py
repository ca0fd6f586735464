"""The solver layer: block-separable NLPs compiled per block (problems/blocks.py), the backends and
the `problem.solver` section (problems/backends.py), the compiled walking NLP against its SX graph."""
import casadi as ca
import numpy as np
import pytest

from gtl_pipeline.checks import ConfigError
from gtl_pipeline.problems import blocks as blocks_mod
from gtl_pipeline.problems.backends import BACKENDS, parse_solver_section
from gtl_pipeline.problems.blocks import BlockKind, BlockNLP, CompileUnavailable, compile_functions


def _toy(p_scale=1.0):
    """A chain of 5 'knots' x_k in R^2: a stage kind on (x_k, x_k+1) with a nonlinear defect and cost,
    a point kind with an inequality, and a mean row over every knot with a parameter offset."""
    n_k = 5
    p = ca.SX.sym("p", 2)
    z = ca.SX.sym("z", 4)
    pz = ca.SX.sym("pz", 1)
    stage = BlockKind("toy_stage", ca.Function("toy_stage", [z, pz], [
        (z[0] - pz) ** 2 + ca.sin(z[1]) * z[2] + z[3] ** 4,
        ca.vertcat(z[2] - z[0] - 0.1 * ca.cos(z[1]), z[3] * z[0] - z[1] ** 2)]), {"defect": slice(0, 2)})
    x = ca.SX.sym("x", 2)
    px = ca.SX.sym("px", 1)
    point = BlockKind("toy_point", ca.Function("toy_point", [x, px], [
        0.1 * ca.sumsqr(x), ca.vertcat(x[0] ** 2 + x[1] ** 2 - px, ca.exp(x[1]))]), {"circle": slice(0, 1), "m": slice(1, 2)})
    nlp = BlockNLP(2 * n_k, p)
    gs = nlp.add_group(stage, [[2 * k, 2 * k + 1, 2 * k + 2, 2 * k + 3] for k in range(n_k - 1)],
                       [p[0] * p_scale * (k + 1) / n_k for k in range(n_k - 1)])
    gp = nlp.add_group(point, [[2 * k, 2 * k + 1] for k in range(n_k)], [p[1] + k for k in range(n_k)])
    for k in range(n_k - 1):
        nlp.rows(gs, k, "defect", 0, 0, "defect")
    for k in range(n_k):
        nlp.rows(gp, k, "circle", -np.inf, 0, "circle")
    nlp.sum_row([(gp, k, 1, 1.0 / n_k) for k in range(n_k)], 0, 0, "mean", offset=-(1.3 + p[1]))
    return nlp


def test_compiled_blocks_evaluate_the_same_nlp_as_the_inlined_graph(tmp_path):
    nlp = _toy()
    w = ca.SX.sym("w", nlp.n_w)
    f, g = nlp.sx(w)
    S = ca.nlpsol("s", "ipopt", {"x": w, "p": nlp.p, "f": f, "g": g}, {"ipopt": {"print_level": 0, "sb": "yes"}, "print_time": False})
    c = nlp.compiled(cache_dir=tmp_path, flags=("-O0",))
    C = ca.nlpsol("c", "ipopt", c["nlp"], {**c["options"], "ipopt": {"print_level": 0, "sb": "yes"}, "print_time": False,
                                           "calc_lam_p": False})
    rng = np.random.default_rng(0)
    for _ in range(3):
        x, p, lam = rng.standard_normal(nlp.n_w), rng.standard_normal(2), rng.standard_normal(nlp.n_g)
        for name, args in (("nlp_f", [x, p]), ("nlp_g", [x, p]), ("nlp_grad_f", [x, p]), ("nlp_jac_g", [x, p]),
                           ("nlp_hess_l", [x, p, 0.7, lam])):
            a, b = S.get_function(name)(*args), C.get_function(name)(*args)
            a, b = (a if isinstance(a, (list, tuple)) else [a]), (b if isinstance(b, (list, tuple)) else [b])
            for u, v in zip(a, b):
                assert float(ca.norm_inf(ca.DM(u) - ca.DM(v))) < 1e-12, name
    bounds = dict(lbg=nlp.lbg, ubg=nlp.ubg, p=[0.3, 0.2])
    rs, rc = S(x0=np.full(nlp.n_w, 0.1), **bounds), C(x0=np.full(nlp.n_w, 0.1), **bounds)
    assert S.stats()["success"] and C.stats()["success"]
    assert S.stats()["iter_count"] == C.stats()["iter_count"]
    np.testing.assert_allclose(np.asarray(rs["x"]), np.asarray(rc["x"]), atol=1e-10)
    assert [n for n, _, _ in nlp.constraint_groups()] == ["defect", "circle", "mean"]


def test_full_lagrangian_is_the_gradient_and_whole_hessian_of_the_inlined_graph(tmp_path):
    """What fatrop's interface asks for (nlp_hess_l): both triangles, and sigma grad f + J^T lam."""
    nlp = _toy()
    w, sigma, lam = ca.SX.sym("w", nlp.n_w), ca.SX.sym("s"), ca.SX.sym("l", nlp.n_g)
    f, g = nlp.sx(w)
    L = sigma * f + ca.dot(lam, g)
    ref = ca.Function("ref", [w, nlp.p, sigma, lam], [ca.gradient(L, w), ca.densify(ca.hessian(L, w)[0])])
    got = nlp.compiled(cache_dir=tmp_path, flags=("-O0",), full_hessian=True)["lagrangian"]
    rng = np.random.default_rng(1)
    for _ in range(3):
        args = [rng.standard_normal(nlp.n_w), rng.standard_normal(2), 0.7, rng.standard_normal(nlp.n_g)]
        for u, v in zip(ref(*args), got(*args)):
            assert float(ca.norm_inf(ca.DM(u) - ca.densify(ca.DM(v)))) < 1e-12


def test_dropped_hessian_kinds_leave_out_their_curvature_and_keep_the_optimum(tmp_path):
    """drop_hessian: the Lagrangian Hessian without one kind's rows and cost (an inexact Newton
    matrix, the benchmark's lever), the Jacobian exact, and Ipopt still reaching the same optimum."""
    nlp = _toy()
    exact = nlp.compiled(cache_dir=tmp_path, flags=("-O0",))["options"]
    drop = nlp.compiled(cache_dir=tmp_path, flags=("-O0",), drop_hessian=("toy_point",))
    x, p = ca.SX.sym("x", nlp.n_w), ca.SX.sym("p", 2)
    sigma, lam = ca.SX.sym("s"), ca.SX.sym("lam", nlp.n_g)
    n_k = nlp.n_w // 2
    # the point kind's part of sigma f + lam' g: its cost, its circle rows (after the 2 (n_k - 1) defect rows), its share of the mean (the last row)
    L_point = sum(sigma * 0.1 * ca.sumsqr(x[2 * k:2 * k + 2]) + lam[2 * (n_k - 1) + k] * (x[2 * k] ** 2 + x[2 * k + 1] ** 2)
                  + lam[nlp.n_g - 1] / n_k * ca.exp(x[2 * k + 1]) for k in range(n_k))
    H_point = ca.Function("hp", [x, p, sigma, lam], [ca.triu(ca.hessian(L_point, x)[0])])
    rng = np.random.default_rng(1)
    for _ in range(3):
        xv, pv, lv = rng.standard_normal(nlp.n_w), rng.standard_normal(2), rng.standard_normal(nlp.n_g)
        he = ca.densify(exact["hess_lag"](xv, pv, 0.7, lv))
        hd = ca.densify(drop["options"]["hess_lag"](xv, pv, 0.7, lv))
        assert float(ca.norm_inf(he - H_point(xv, pv, 0.7, lv) - hd)) < 1e-12
        je, jd = exact["jac_g"](xv, pv)[1], drop["options"]["jac_g"](xv, pv)[1]
        assert float(ca.norm_inf(ca.densify(je) - ca.densify(jd))) < 1e-14
    opts = {"ipopt": {"print_level": 0, "sb": "yes"}, "print_time": False, "calc_lam_p": False}
    E = ca.nlpsol("e", "ipopt", nlp.compiled(cache_dir=tmp_path, flags=("-O0",))["nlp"], {**exact, **opts})
    D = ca.nlpsol("d", "ipopt", drop["nlp"], {**drop["options"], **opts})
    bounds = dict(x0=np.full(nlp.n_w, 0.1), lbg=nlp.lbg, ubg=nlp.ubg, p=[0.3, 0.2])
    re_, rd = E(**bounds), D(**bounds)
    assert E.stats()["success"] and D.stats()["success"]
    np.testing.assert_allclose(np.asarray(rd["x"]), np.asarray(re_["x"]), atol=1e-6)
    # the config's way in: problem.solver.drop_hessian, a list of kind names, checked against the NLP's kinds
    assert parse_solver_section({"drop_hessian": ["toy_point"]})["drop_hessian"] == ["toy_point"]
    assert parse_solver_section(None)["drop_hessian"] == []
    with pytest.raises(ConfigError, match="problem.solver.drop_hessian"):
        parse_solver_section({"drop_hessian": "toy_point"})
    with pytest.raises(ConfigError, match="'nosuch' is not a block kind of this NLP"):
        nlp.compiled(cache_dir=tmp_path, flags=("-O0",), drop_hessian=("nosuch",))


def test_compiled_code_is_cached_by_digest(tmp_path, monkeypatch):
    logs = []
    _toy().library(cache_dir=tmp_path, flags=("-O0",), log=logs.append)
    assert len(logs) == 1 and "compiling" in logs[0]
    n_libs = len(list(tmp_path.glob("*.so")))
    with monkeypatch.context() as m:  # a hit: loaded, and nothing differentiated or generated
        m.setattr(BlockKind, "derivatives", lambda self: pytest.fail("a cache hit differentiated a block"))
        m.setattr(ca.CodeGenerator, "add", lambda self, f: pytest.fail(f"a cache hit generated {f.name()}"), raising=False)
        lib = _toy().library(cache_dir=tmp_path, flags=("-O0",), log=logs.append)
    assert len(logs) == 1 and len(list(tmp_path.glob("*.so"))) == n_libs
    sp_files = sorted(tmp_path.glob("*.sparsity"))
    assert len(sp_files) == len(lib["sparsity"])
    for f in sp_files:
        f.write_text("not a sparsity\n")  # corrupt: recomputed and rewritten, never trusted
    again = _toy().library(cache_dir=tmp_path, flags=("-O0",), log=logs.append)
    assert [s.get_triplet() for pair in again["sparsity"] for s in pair] == \
        [s.get_triplet() for pair in lib["sparsity"] for s in pair]
    assert all("not a sparsity" not in f.read_text() for f in sp_files) and len(logs) == 1
    _toy(p_scale=2.0).library(cache_dir=tmp_path, flags=("-O0",), log=logs.append)  # only the parameters changed
    assert len(logs) == 2 and "compiling 1 functions" in logs[1]
    assert not list(tmp_path.glob(".gen-*")), "temporary build folders are removed"


def test_concurrent_compiles_leave_one_whole_library(tmp_path):
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(2) as ex:
        paths = list(ex.map(_compile_toy_stage, [str(tmp_path)] * 2))
    assert paths[0] == paths[1]
    f = ca.external("toy_stage_val", paths[0])
    assert np.isfinite(float(f([0.1, 0.2, 0.3, 0.4], 0.5)[0]))


def _compile_toy_stage(root):
    k = _toy().groups[0].kind
    xs, ps = ca.SX.sym("x", k.nx), ca.SX.sym("p", k.np_)
    return str(compile_functions([[ca.Function("toy_stage_val", [xs, ps], list(k.fn(xs, ps)))]], cache_dir=root,
                                 flags=("-O0",))["toy_stage_val"])


def test_no_compiler_is_one_clear_error(tmp_path):
    with pytest.raises(CompileUnavailable, match="no C compiler 'no-such-cc'"):
        _toy().library(cache_dir=tmp_path, compiler="no-such-cc")


def test_cached_functions_are_built_once_and_loaded_after(tmp_path):
    from gtl_pipeline.problems.blocks import cached_functions

    x = ca.SX.sym("x", 2)
    calls = []

    def build():
        calls.append(1)
        return {"f": ca.Function("f", [x], [ca.sin(x) * x[0]]), "g": ca.Function("g", [x], [ca.sumsqr(x)])}

    a = cached_functions("toy", b"key 1", build, cache_dir=tmp_path)
    b = cached_functions("toy", b"key 1", build, cache_dir=tmp_path)  # loaded: not built again
    assert len(calls) == 1 and set(b) == {"f", "g"} and b["f"].name_in() == a["f"].name_in()
    assert float(ca.norm_inf(b["f"]([0.3, -1.2]) - a["f"]([0.3, -1.2]))) == 0.0
    cached_functions("toy", b"key 2", build, cache_dir=tmp_path)  # another key: built
    assert len(calls) == 2
    for f in tmp_path.glob("toy_f_*.casadi"):
        f.write_text("not a function")  # corrupt: rebuilt and rewritten, never trusted
    c = cached_functions("toy", b"key 1", build, cache_dir=tmp_path)
    assert len(calls) == 3 and float(c["g"]([3.0, 4.0])) == 25.0
    cached_functions("toy", b"key 1", build, cache_dir=tmp_path)
    assert len(calls) == 3 and not list(tmp_path.glob(".toy*"))


def test_solver_section_is_checked_with_the_config():
    assert parse_solver_section(None)["backend"] == "ipopt"
    assert set(BACKENDS) == {"ipopt", "sqpmethod", "fatrop"}
    for bad, field in (({"backend": "snopt"}, "problem.solver.backend"), ({"codegen": "maybe"}, "problem.solver.codegen"),
                       ({"codegen_flags": "-O1"}, "problem.solver.codegen_flags"), ({"tol": 1}, "problem.solver.tol"),
                       ({"options": [1]}, "problem.solver.options"), ({"warm_mu_init": 2.0}, "problem.solver.warm_mu_init")):
        with pytest.raises(ConfigError, match=field):
            parse_solver_section(bad)
    from gtl_pipeline.problems.swingup.problem import SwingUpProblem

    with pytest.raises(ConfigError, match="problem.solver.backend"):
        SwingUpProblem({"name": "swingup", "solver": {"backend": "snopt"}})


WALK = {"name": "talos_walk", "knots": 8, "L_T": 50}


@pytest.fixture(scope="module")
def walking_pair():
    from gtl_pipeline.problems.talos_walk import TalosWalkProblem

    compiled = TalosWalkProblem({**WALK, "solver": {"codegen": "on"}}).build()
    sx = TalosWalkProblem({**WALK, "solver": {"codegen": "off"}}).build()
    return compiled, sx


@pytest.mark.slow
def test_compiled_walking_nlp_reaches_the_sx_optimum(walking_pair):
    compiled, sx = walking_pair
    assert compiled.mode == "compiled" and sx.mode == "sx"
    pb = compiled.problem
    ts = pb.task_space
    centre = 0.5 * (ts.low + ts.high)  # the full declared ranges have corners that do not converge at 8 knots
    for tau in (centre, centre + 0.1 * (ts.high - ts.low) * np.sign(np.sin(np.arange(ts.m) + 1.0))):
        a, b = compiled.solve(tau), sx.solve(tau)
        assert a.outcome == b.outcome == "solved" and a.iterations == b.iterations
        assert np.abs(a.X - b.X).max() < 1e-8 and a.cost == pytest.approx(b.cost, rel=1e-9)
    # guided: the penalty is added to the compiled blocks (SX derivatives of a quadratic) the same way
    Z = a.X + 0.02
    ga = compiled.solve(tau, Z_X=Z, Z_T=a.T, rho=1.0, x0=pb.guess_from_trajectory(tau, Z, a.T))
    gb = sx.solve(tau, Z_X=Z, Z_T=a.T, rho=1.0, x0=pb.guess_from_trajectory(tau, Z, a.T))
    assert ga.success and np.abs(ga.X - gb.X).max() < 1e-7 and ga.guide_distance == pytest.approx(gb.guide_distance, rel=1e-6)
    # the pull is real: the guided solution is closer to the targets (in the penalty's norm) than the optimum
    D_opt = float(compiled._outputs(a.w, compiled.parameters(tau, Z_X=Z, Z_T=a.T, rho=1.0))[4])
    assert 0 < ga.guide_distance < D_opt


@pytest.mark.slow
def test_primal_lift_gives_the_stance_wrench_of_the_joints(walking_pair):
    """guess_from_trajectory of an optimum's samples carries the optimum's base motion and wrench."""
    compiled, _ = walking_pair
    pb = compiled.problem
    tau = pb.task_space.sample(1, 12)[0]
    r = compiled.solve(tau)
    V, G = pb.split_numeric(r.w), pb.split_numeric(pb.guess_from_trajectory(tau, r.X, r.T))
    S = pb.split_numeric(pb.initial_guess(tau))  # the earlier guess: static weight, base at rest
    for key in ("f", "vb", "ab"):  # resampled knots: close to the optimum's, far closer than the static guess
        assert np.abs(G[key] - V[key]).max() < 0.3 * np.abs(S[key] - V[key]).max(), key


@pytest.mark.slow
def test_no_compiler_falls_back_to_the_interpreter_with_one_line(monkeypatch, capsys):
    from gtl_pipeline.problems.talos_walk import TalosWalkProblem

    monkeypatch.setattr(blocks_mod.shutil, "which", lambda name: None)
    s = TalosWalkProblem({**WALK, "knots": 4, "solver": {"codegen": "auto"}}).build()
    assert s.mode == "sx"
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no C compiler" in err[0] and "SX interpreter" in err[0]


@pytest.mark.parametrize("variant", ["energy", "smooth"])
def test_walking_outputs_are_each_samples_inverse_dynamics(variant):
    """The walking transcription's `outputs` (one per-sample Function mapped over the L_T samples: not
    expanded into SX when the NLP is built) against each sample's interpolant and inverse dynamics
    evaluated one at a time, and the cost against the inlined NLP's objective and a direct sum; the SX
    fields are made on first access."""
    from gtl_pipeline.problems.schemes import get_scheme, sample_grid
    from gtl_pipeline.problems.talos_walk import TalosWalkProblem
    from gtl_pipeline.problems.talos_walk.morphology import F_SCALE, L_SCALE

    pb = TalosWalkProblem({"name": "talos_walk", "knots": 4, "L_T": 20, "variant": variant})
    tr = pb.transcribe()
    assert not {"g", "J", "U_samples", "extras", "scalars"} & set(vars(tr)), "built before first use"
    ts = pb.task_space
    tau = ts.low + (ts.high - ts.low) * np.linspace(0.3, 0.7, ts.m)
    w = pb.initial_guess(tau) + 0.05 * np.random.default_rng(3).standard_normal(pb.n_w)  # joints, base and wrench move
    out = {n: np.asarray(v) for n, v in zip(tr.outputs.name_out(), tr.outputs(w, tau))}
    V, tq, fns, o = pb.split_numeric(w), pb.task_quantities(tau), pb._functions(), pb.opts
    h = (tq["tn"]["duration"] if pb.gait16 else V["T"].item()) / pb.N
    sch = get_scheme(o["scheme"])
    close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-11 * (1 + np.abs(b).max()))  # noqa: E731
    for i, (k, s) in enumerate(zip(*sample_grid(pb.L_T, pb.N))):
        q, v, a = (np.asarray(x, float).ravel() for x in sch.interp(
            V["q"][:, k], V["v"][:, k], V["a"][:, k], V["q"][:, k + 1], V["v"][:, k + 1], V["a"][:, k + 1], h, s))
        bq, bv, u, f = (np.asarray(x).ravel() for x in fns["sample"](q, v, a, tq["morph"], tq["gravity"]))
        close(out["X_samples"][i], np.concatenate([q, v]))
        close(out["U_samples"][i], u)
        assert np.abs(u).max() > 1.0  # a real load
        for name, ref in (("base_q", bq), ("base_v", bv), ("stance_wrench", f)):
            close(out[f"extra_{name}"][i], ref)
    # the cost: the NLP's objective, and the effort and impact terms summed here from the knots
    J_nlp = float(ca.Function("J", [tr.w, tr.tau], [tr.J])(w, tau))
    assert out["J"].item() == pytest.approx(J_nlp, rel=1e-12) and out["scalar_cost_total"].item() == pytest.approx(J_nlp, rel=1e-10)
    knots = [fns["knot"](V["q"][:, k], V["v"][:, k], V["a"][:, k], V["vb"][:, k], V["ab"][:, k], V["f"][:, k] * F_SCALE,
                         tq["morph"], tq["gravity"]) for k in range(pb.N + 1)]
    e_u = np.array([np.sum((np.asarray(kn[3]).ravel() * pb.effort_weights()) ** 2) for kn in knots])
    effort = o["effort_coefficient"] * h * (e_u.sum() - 0.5 * (e_u[0] + e_u[-1]))
    impact = -0.5 * o["impact_weight"] * float(np.dot(np.asarray(knots[-1][8]).ravel(), V["lam"].ravel() * L_SCALE))
    assert out["scalar_cost_effort"].item() == pytest.approx(effort, rel=1e-12)
    assert out["scalar_cost_impact_loss"].item() == pytest.approx(impact, rel=1e-12, abs=1e-14)
    if "extra_cost_terms" in out:  # the cost so far at each sample: zero at the start, the split at the end
        np.testing.assert_array_equal(out["extra_cost_terms"][0], 0.0)
        close(out["extra_cost_terms"][-1], np.array([out[f"scalar_cost_{t}"].item() for t in
                                                    ("effort", "impact_loss", "posture_reg", "accel_reg", "jerk_reg", "total")]))
    # on first access: the SX fields, the same numbers
    U_sx = ca.Function("U", [tr.w, tr.tau], [tr.U_samples, *tr.extras.values()])(w, tau)
    close(np.asarray(U_sx[0]), out["U_samples"])
    assert list(tr.extras) == [n[len("extra_"):] for n in tr.outputs.name_out() if n.startswith("extra_")]
    assert {"J", "U_samples", "extras"} <= set(vars(tr))


def test_guided_budget_bounds_every_guided_attempt_and_not_the_original_solve():
    """problem.solver.guided_max_iter caps a guided task's attempts (warm, then the cold fallback) and
    a solve from a prediction; the original solve keeps the backend's max_iter (its verdicts need it)."""
    from gtl_pipeline.problems.swingup.problem import SwingUpProblem

    for bad in (-1, 2.5, True):
        with pytest.raises(ConfigError, match="problem.solver.guided_max_iter"):
            parse_solver_section({"guided_max_iter": bad})
    raw = {"name": "swingup", "solver": {"guided_max_iter": 3}}
    solver = SwingUpProblem(raw).build()
    assert solver.guided_max_iter == 3
    assert SwingUpProblem({"name": "swingup", "solver": {"guided_max_iter": 0}}).build().guided_max_iter is None
    pb = solver.problem
    tau = 0.5 * (pb.task_space.low + pb.task_space.high)
    original = solver.solve_task(tau)
    assert original.success and original.iterations > 3  # not capped
    # targets far from any optimum: the guided task cannot converge in 3 iterations, from either start
    Z_X, Z_T = original.X + 1.0, original.T
    guided = solver.solve_task(tau, Z_X, Z_T, rho=1.0)
    assert not guided.success and guided.start == "cold_fallback" and guided.iterations <= 3
    uncapped = SwingUpProblem({"name": "swingup"}).build().solve_task(tau, Z_X, Z_T, rho=1.0)
    assert uncapped.success and uncapped.iterations > 3

