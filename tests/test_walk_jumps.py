"""Discontinuities of a task -> optimum map (talos_walk/jumps.py) and their figures, on synthetic maps."""
import numpy as np
import pytest
from matplotlib.figure import Figure

from gtl_pipeline.problems.talos_walk.figures import plot_jump_map, plot_jump_sweep
from gtl_pipeline.problems.talos_walk.jumps import largest_change, map_jumps, sweep_jumps


def _field(d, w, step_at=0.3, step=0.1, slope=0.5):
    """[len(d), len(w), 5, 12]: smooth in both parameters (slopes far above 0.01 rad per cell), plus a
    jump of `step` rad in joint 3 at sample 2 where w crosses step_at."""
    D, W = np.meshgrid(d, w, indexing="ij")
    Q = np.zeros(D.shape + (5, 12))
    Q[..., :, :] = (slope * D + 0.8 * W ** 2)[..., None, None] * np.linspace(0.5, 1.0, 12)
    Q[..., 2, 3] += step * (W > step_at)
    return Q


def test_map_jumps_finds_the_step_not_the_slopes():
    d, w = np.linspace(0.45, 1.4, 12), np.linspace(0.0, 0.5, 12)
    Q = _field(d, w)
    ok = np.ones((12, 12), bool)
    r = map_jumps(Q, ok)
    assert r["pairs"] == 2 * 12 * 11
    assert r["above_thr"] > 100  # the plain 0.01 rad rule flags the smooth slopes too
    j_step = int(np.nonzero(w > 0.3)[0][0])  # the first column past the step
    found = sorted((i, j, i2, j2) for i, j, i2, j2, *_ in r["jumps"])
    assert found == [(i, j_step - 1, i, j_step) for i in range(12)]
    for *_, dist, exc in r["jumps"]:
        assert dist > 0.1 and exc > 0.05
    assert r["unresolved"] == []
    # no step: no jump
    assert map_jumps(_field(d, w, step=0.0), ok)["jumps"] == []


def test_map_jumps_without_neighbours_is_unresolved_and_skips_missing_cells():
    d, w = np.linspace(0.45, 1.4, 4), np.linspace(0.0, 0.5, 4)
    Q = _field(d, w, step_at=0.2)
    ok = np.ones((4, 4), bool)
    ok[:, 0] = False  # the column before the step has no optimum: the pair across the step has no trend
    ok[:, 3] = False
    r = map_jumps(Q, ok)
    assert r["jumps"] == [] and len(r["unresolved"]) >= 4
    assert all(ok[i, j] and ok[i2, j2] for i, j, i2, j2, _ in r["unresolved"])


def test_sweep_jumps_and_the_largest_change():
    x = np.linspace(0.0, 0.5, 51)
    Q = np.zeros((51, 5, 12))
    Q[:, :, 0] = 0.05 * x[:, None]  # smooth: 5e-4 rad between neighbours
    Q[x > 0.21, 3, 7] += 0.2
    ok = np.ones(51, bool)
    ok[10] = False
    r = sweep_jumps(x, Q, ok)
    assert len(r["jumps"]) == 1 and r["jumps"][0] == pytest.approx(0.215, abs=0.006)
    assert r["jump_sizes"][0] == pytest.approx(0.2, abs=1e-3)
    assert len(r["pairs"]) == 49  # the failed value is skipped, its neighbours are one pair
    a, b = r["jump_pairs"][0]
    assert largest_change(Q[a], Q[b]) == (3, 7)
    assert sweep_jumps(x, Q * 0.0)["jumps"] == []
    assert r["trend_jumps"] == r["jumps"]  # the step is not the trend of its neighbours either
    # steep but smooth (0.03 rad per value): every pair above 0.01 rad, no trend jump
    steep = np.zeros((51, 5, 12))
    steep[:, 2, 9] = 1.5 * x
    s = sweep_jumps(x, steep)
    assert len(s["jumps"]) == 50 and s["trend_jumps"] == []
    steep[x > 0.3, 2, 9] += 0.3
    assert len(sweep_jumps(x, steep)["trend_jumps"]) == 1


def test_jump_figures_draw_on_given_axes():
    d, w = np.linspace(0.45, 1.4, 6), np.linspace(0.0, 0.5, 6)
    Q = _field(d, w)
    ok = np.ones((6, 6), bool)
    ok[0, 0] = False
    r = map_jumps(Q, ok)
    fig = Figure()
    ax1, ax2 = fig.subplots(1, 2)
    m = plot_jump_map(ax1, d, w, Q[:, :, 2, 3], ok, r["jumps"], r["unresolved"])
    assert m.get_array().mask.sum() == 1  # the cell without an optimum is masked (grey)
    assert len(ax1.lines) == len(r["jumps"]) + len(r["unresolved"]) > 0
    x = np.linspace(0, 1, 20)
    y = np.where(x > 0.5, 1.0, 0.0)
    y[3] = np.nan
    plot_jump_sweep(ax2, x, y, jumps=[0.5], xlabel="pelvis_sway")
    assert ax2.get_xlabel() == "pelvis_sway" and len(ax2.lines) == 3  # the optima, the missing one, the jump
