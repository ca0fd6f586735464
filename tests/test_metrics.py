import math

import numpy as np
import pytest

from gtl_pipeline.metrics import (
    MODE_ESTIMATOR,
    format_table,
    histogram_mode,
    kde_mode,
    norm_inf_error,
    paired_bootstrap_ci,
    seed_paired_ci,
    summarize_errors,
    threshold_key,
)


def test_norm_inf_error_exact():
    ref = np.zeros((2, 3, 3))
    pred = np.zeros((2, 3, 3))
    pred[0, 1, 0] = 0.5
    pred[0, 2, 2] = -2.0  # channel 2 dominates task 0
    pred[1, 0, 1] = -0.25
    np.testing.assert_array_equal(norm_inf_error(pred, ref), [2.0, 0.25])
    np.testing.assert_array_equal(norm_inf_error(pred, ref, channels=[0, 1]), [0.5, 0.25])
    np.testing.assert_array_equal(norm_inf_error(pred, ref, channels=[2]), [2.0, 0.0])
    np.testing.assert_array_equal(norm_inf_error(pred, ref, channels=(-1,)), [2.0, 0.0])
    # a single trajectory [L_T, p]
    out = norm_inf_error(pred[0], ref[0], channels=[0])
    assert out.shape == (1,) and out[0] == 0.5
    # symmetric, and nonzero reference
    np.testing.assert_array_equal(norm_inf_error(ref + 1, pred + 1), [2.0, 0.25])


def test_norm_inf_error_errors_and_nan():
    a = np.zeros((2, 3, 3))
    with pytest.raises(ValueError, match="shape"):
        norm_inf_error(a, np.zeros((2, 3, 2)))
    with pytest.raises(ValueError, match="range"):
        norm_inf_error(a, a, channels=[3])
    with pytest.raises(ValueError):
        norm_inf_error(np.zeros(3), np.zeros(3))
    b = a.copy()
    b[1, 0, 0] = np.nan
    out = norm_inf_error(b, a)
    assert out[0] == 0.0 and math.isnan(out[1])


def test_summarize_errors_exact():
    e = np.array([0.001, 0.002, 0.02, 0.5, 0.005])
    s = summarize_errors(e, thresholds=(0.01, 0.1))
    assert s["n"] == 5 and s["n_nonfinite"] == 0
    assert s["mean"] == pytest.approx(0.528 / 5)
    assert s["median"] == 0.005
    assert s["max"] == 0.5
    # numpy's linear interpolation: position 0.9 * 4 = 3.6 between 0.02 and 0.5
    assert s["p90"] == pytest.approx(0.02 + 0.6 * (0.5 - 0.02))
    assert s["frac_above_0.01"] == pytest.approx(0.4)
    assert s["frac_above_0.1"] == pytest.approx(0.2)
    assert threshold_key(0.01) == "frac_above_0.01"
    # strictly above: an error equal to the threshold does not count
    assert summarize_errors([0.01, 0.02])["frac_above_0.01"] == 0.5


@pytest.mark.parametrize("sigma,seed", [(0.25, 0), (0.5, 0), (0.5, 1), (0.5, 2)])
def test_mode_is_the_kde_peak_of_the_error_itself(sigma, seed):
    """Log-normal errors: the mode exp(mu - sigma^2) is found within 15% (n = 5000), whereas the
    old log10-histogram peak sits at the median exp(mu)."""
    mu = math.log(0.01)
    e = np.random.default_rng(seed).lognormal(mu, sigma, 5000)
    true_mode = math.exp(mu - sigma**2)
    s = summarize_errors(e)
    assert s["mode"] == pytest.approx(true_mode, rel=0.15)
    assert s["mode"] == kde_mode(e)
    assert s["mode_estimator"] == MODE_ESTIMATOR and "KDE" in MODE_ESTIMATOR and "Silverman" in MODE_ESTIMATOR
    if sigma == 0.5 and seed == 0:  # the histogram of log10(e) converges to the median instead (1.28 x the mode)
        big = np.random.default_rng(seed).lognormal(mu, sigma, 200_000)
        assert histogram_mode(big) == pytest.approx(math.exp(mu), rel=0.05)


def test_kde_mode_edge_cases():
    assert kde_mode(np.full(4, 0.2)) == pytest.approx(0.2)
    assert kde_mode([0.3]) == 0.3
    assert math.isnan(kde_mode([np.nan, np.inf]))
    assert math.isnan(summarize_errors([])["mode"]) and summarize_errors([])["mode_estimator"] == MODE_ESTIMATOR
    # a tight cluster and a broad tail: the peak of the cluster
    rng = np.random.default_rng(0)
    e = np.concatenate([3e-3 + 1e-4 * rng.normal(size=300), rng.uniform(0, 0.5, 100)])
    assert kde_mode(e) == pytest.approx(3e-3, rel=0.05)
    # ties (IQR = 0) fall back to the standard deviation for the bandwidth
    assert kde_mode(np.array([0.1] * 20 + [0.5])) == pytest.approx(0.1, abs=0.02)


def test_histogram_mode_is_kept_for_comparison():
    # exact: 3 bins over [1e-3, 1e-1] in log space, counts (1, 3, 1) -> centre of the middle bin
    e2 = np.array([1e-3, 10**-2.1, 1e-2, 10**-1.9, 1e-1])
    assert histogram_mode(e2, bins=3) == pytest.approx(1e-2)
    assert histogram_mode(np.full(4, 0.2)) == pytest.approx(0.2)


def test_summarize_errors_nonfinite_and_empty():
    s = summarize_errors([0.1, np.nan, 0.3, np.inf])
    assert s["n"] == 2 and s["n_nonfinite"] == 2
    assert s["mean"] == pytest.approx(0.2) and s["max"] == 0.3
    e = summarize_errors([])
    assert e["n"] == 0 and math.isnan(e["mean"]) and math.isnan(e["frac_above_0.01"])


def test_paired_bootstrap_contains_true_difference():
    rng = np.random.default_rng(1)
    n = 400
    b = rng.lognormal(-4, 1.0, n)  # widely spread errors per task
    a = b + rng.normal(0.002, 0.001, n)  # a is worse by 0.002 on average (the true difference)
    ci = paired_bootstrap_ci(a, b, statistic="mean", n_boot=2000, seed=0)
    assert ci["low"] < 0.002 < ci["high"]
    assert ci["low"] < ci["diff"] < ci["high"]
    assert ci["diff"] == pytest.approx(a.mean() - b.mean())
    assert ci["low"] > 0  # excludes 0: the difference is large against its paired noise
    # pairing matters: the paired CI is much narrower than the spread of the errors themselves
    assert ci["high"] - ci["low"] < 0.1 * b.std()
    # deterministic by seed
    assert paired_bootstrap_ci(a, b, n_boot=2000, seed=0) == ci
    # reversed order flips the sign
    r = paired_bootstrap_ci(b, a, n_boot=2000, seed=0)
    assert r["diff"] == pytest.approx(-ci["diff"]) and r["high"] < 0


def test_paired_bootstrap_no_difference_contains_zero():
    rng = np.random.default_rng(2)
    a = rng.lognormal(-4, 1.0, 300)
    b = rng.permutation(a)  # same distribution, no systematic difference
    for stat in ("mean", "median", "p90"):
        ci = paired_bootstrap_ci(a, b, statistic=stat, n_boot=1000, seed=0)
        assert ci["low"] < 0 < ci["high"], stat
    ci = paired_bootstrap_ci(a, b, statistic=lambda x: float(np.mean(x)), n_boot=200, seed=0)
    assert ci["low"] < 0 < ci["high"]


def test_paired_bootstrap_validation():
    with pytest.raises(ValueError, match="equal"):
        paired_bootstrap_ci(np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match="statistic"):
        paired_bootstrap_ci(np.ones(3), np.ones(3), statistic="mode2")
    with pytest.raises(ValueError, match="finite"):
        paired_bootstrap_ci(np.array([1.0, np.nan]), np.ones(2))


def test_format_table_exact():
    rows = [
        {"method": "GTL", "n": 100, "mean": 0.0123456, "frac": 0.5},
        {"method": "baseline", "n": 7, "mean": 1.5},
    ]
    out = format_table(rows, ["method", "n", ("mean", "mean err"), "frac"])
    assert out == (
        "method      n  mean err  frac\n"
        "--------  ---  --------  ----\n"
        "GTL       100   0.01235   0.5\n"
        "baseline    7       1.5"
    )
    assert format_table([], ["a"]) == "a\n-"


def test_seed_paired_ci_widens_with_the_disagreement_between_seeds():
    """Three runs whose own differences agree give an interval close to one run's bootstrap; runs
    whose differences disagree (one seed reverses the sign) give a much wider one, with 0 inside."""
    rng = np.random.default_rng(0)
    base = [rng.lognormal(-4, 0.5, 200) for _ in range(3)]
    agree = [(b * 0.8, b) for b in base]  # a is 20% better in every run
    ci = seed_paired_ci(agree, statistic="median", seed=1)
    assert ci["n_runs"] == 3 and len(ci["per_run"]) == 3 and ci["high"] < 0
    assert ci["low"] <= ci["diff"] <= ci["high"]
    one = paired_bootstrap_ci(*agree[0], statistic="median", seed=1)
    assert (ci["high"] - ci["low"]) < 2 * (one["high"] - one["low"])
    disagree = [(base[0] * 0.8, base[0]), (base[1] * 0.8, base[1]), (base[2] * 1.4, base[2])]
    wide = seed_paired_ci(disagree, statistic="median", seed=1)
    assert wide["low"] < 0 < wide["high"]  # the reversing seed puts 0 inside
    assert (wide["high"] - wide["low"]) > 3 * (ci["high"] - ci["low"])
    # failed (non-finite) tasks are left out of their run only; bad input is refused
    a, b = base[0].copy(), base[0].copy()
    a[:5] = np.inf
    assert seed_paired_ci([(a, b)], statistic="mean")["diff"] == 0.0
    with pytest.raises(ValueError):
        seed_paired_ci([], statistic="mean")
    with pytest.raises(ValueError):
        seed_paired_ci([(a[:3], b)], statistic="mean")
