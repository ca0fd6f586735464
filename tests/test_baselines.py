import numpy as np
import pytest

from gtl_pipeline.baselines import (KNNBaseline, PolynomialRidge, fit_baselines, monomial_exponents, select_knn,
                                    select_ridge)
from gtl_pipeline.metrics import norm_inf_error

L_T = 16


def cubic_map(n, seed, jump=0.0):
    """tau in [-1, 1]^2 -> X [n, L_T, 2] cubic in tau (plus `jump` * sign(tau_0)), T quadratic."""
    rng = np.random.default_rng(seed)
    tau = rng.uniform(-1, 1, (n, 2))
    t = np.linspace(0, 1, L_T)[None, :]
    a, b = tau[:, :1], tau[:, 1:]
    x0 = (a**3 - 0.5 * a * b + b**2) * t + jump * np.sign(a) * t
    x1 = (2.0 * b - a**2 * b) * (1 - t)
    T = 1.0 + 0.3 * tau[:, 0] ** 2 - 0.2 * tau[:, 1]
    return tau, np.stack([x0, x1], -1), T


def test_monomials():
    assert monomial_exponents(2, 2) == [(), (0,), (1,), (0, 0), (0, 1), (1, 1)]
    assert len(monomial_exponents(5, 3)) == 56


def test_ridge_recovers_a_cubic_and_the_split_fit_a_jump():
    tau, X, T = cubic_map(200, 0)
    tau_t, X_t, T_t = cubic_map(50, 1)
    model = PolynomialRidge(degree=3, alpha=0.0).fit(tau, X, T)
    Xp, Tp = model.predict(tau_t)
    assert Xp.shape == X_t.shape and Tp.shape == T_t.shape
    assert norm_inf_error(Xp, X_t).max() < 1e-9 and np.abs(Tp - T_t).max() < 1e-9
    assert norm_inf_error(PolynomialRidge(degree=1, alpha=0.0).fit(tau, X, T).predict(tau_t)[0], X_t).max() > 0.1
    # a jump across tau_0 = 0: one fit per side recovers it, one fit over both sides cannot
    tau, X, T = cubic_map(300, 2, jump=1.0)
    tau_t, X_t, T_t = cubic_map(50, 3, jump=1.0)
    split = PolynomialRidge(degree=3, alpha=0.0, split_index=0).fit(tau, X, T)
    assert norm_inf_error(split.predict(tau_t)[0], X_t).max() < 1e-9
    assert np.median(norm_inf_error(PolynomialRidge(degree=3, alpha=0.0).fit(tau, X, T).predict(tau_t)[0], X_t)) > 0.05
    # selection on validation picks a cubic (or more) and the split
    fit = select_ridge(tau, X, T, [0], split_index=0, degrees=(1, 2, 3), alphas=(1e-10, 1e-2))
    assert fit.params["degree"] == 3 and fit.val_metric < 1e-6 and fit.name == "poly3_split"
    assert len(fit.scores) == 6


def test_knn_recovers_a_smooth_map_and_k_is_chosen_on_validation():
    tau, X, T = cubic_map(2000, 0)
    model = KNNBaseline(1).fit(tau, X, T)
    Xp, Tp = model.predict(tau[:20])  # the training tasks themselves: exact with k = 1
    np.testing.assert_array_equal(Xp, X[:20])
    np.testing.assert_array_equal(Tp, T[:20])
    idx = KNNBaseline(3).fit(tau, X, T).neighbours(tau[:5])
    assert idx.shape == (5, 3) and list(idx[:, 0]) == [0, 1, 2, 3, 4]
    tau_t, X_t, T_t = cubic_map(100, 1)
    Xk, Tk = KNNBaseline(5).fit(tau, X, T).predict(tau_t)
    assert np.median(norm_inf_error(Xk, X_t)) < 0.05 and np.median(np.abs(Tk - T_t)) < 0.01
    # noisy targets: averaging helps, so validation prefers k > 1
    noisy = X + np.random.default_rng(5).normal(0, 0.3, (len(X), 1, 1))
    fit = select_knn(tau, noisy, T, [0], ks=(1, 3, 8, 20))
    assert fit.params["k"] > 1 and fit.name == f"knn_k{fit.params['k']}"
    assert fit.val_metric == min(s["val_metric"] for s in fit.scores)
    # the task space is standardised: rescaling one parameter does not change the neighbours
    scaled = tau * np.array([1000.0, 1.0])
    np.testing.assert_array_equal(KNNBaseline(4).fit(scaled, X, T).neighbours(scaled[:7]),
                                  KNNBaseline(4).fit(tau, X, T).neighbours(tau[:7]))


def test_fit_baselines_and_interface():
    tau, X, T = cubic_map(60, 0, jump=1.0)
    fits = fit_baselines(tau, X, T, [0], split_index=0)
    assert [f.name.split("_")[0] for f in fits] == ["knn", f"poly{fits[1].params['degree']}",
                                                   f"poly{fits[2].params['degree']}"]
    assert fits[2].name.endswith("_split") and len(fit_baselines(tau, X, T, [0])) == 2
    for f in fits:
        Xp, Tp = f.model.predict(tau[0])  # one task as [m]
        assert Xp.shape == (1, L_T, 2) and Tp.shape == (1,) and Xp.dtype == np.float64
    with pytest.raises(ValueError, match="tau"):
        fits[0].model.predict(np.zeros((2, 3)))
    with pytest.raises(ValueError):
        KNNBaseline(0)
    with pytest.raises(ValueError):
        PolynomialRidge(degree=2, split_index=5).fit(tau, X, T)


def test_bundle_names_the_switch_parameter():
    from gtl_pipeline.problems.registry import get_bundle, make_problem

    problem = make_problem({"name": "swingup"})
    assert get_bundle("swingup").switch_index(problem) == problem.task_space.names.index("initial_angle")
    walk = get_bundle("talos_walk")
    assert walk.switch_parameter is None and walk.switch_index(None) is None
