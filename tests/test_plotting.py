"""Figures draw on given Agg Axes, return their artists and save; nothing goes through pyplot."""
from __future__ import annotations

import math

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from gtl_pipeline.plotting import plot_error_histogram, plot_prediction_vs_reference, plot_states  # noqa: E402
from gtl_pipeline.problems.swingup.figures import plot_swingup  # noqa: E402
from gtl_pipeline.problems.talos_walk.figures import (plot_joint_angles, plot_sagittal_stick_figure,  # noqa: E402
                                                      step_figure)


def _saved(fig, path):
    fig.savefig(path, dpi=60)
    assert path.stat().st_size > 1000
    with open(path, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def _no_pyplot_figures():
    import matplotlib.pyplot as plt

    return plt.get_fignums() == []


@pytest.fixture
def traj():
    t = np.linspace(0, 2, 50)
    X = np.stack([np.sin(t), np.cos(t), t, t**2], axis=1)
    return t, X


def test_states_and_prediction(tmp_path, traj):
    t, X = traj
    fig = Figure()
    ax = fig.add_subplot()
    lines = plot_states(ax, t, X, [0, 1], ["a", "b"], lw=2)
    assert len(lines) == 2 and all(isinstance(l, Line2D) for l in lines)
    np.testing.assert_allclose(lines[1].get_ydata(), X[:, 1])
    assert lines[0].get_linewidth() == 2
    with pytest.raises(ValueError):
        plot_states(ax, t, X, [0, 1], ["only one"])
    fig2 = Figure()
    axes = fig2.subplots(2, 1)
    pairs = plot_prediction_vs_reference(axes, t, X + 0.1, X, [1, 3], ["theta", "v"])
    assert len(pairs) == 2
    np.testing.assert_allclose(pairs[0][1].get_ydata(), X[:, 1] + 0.1)
    assert axes[1].get_ylabel() == "v"
    with pytest.raises(ValueError, match="need 3 axes"):
        plot_prediction_vs_reference(axes, t, X, X, [0, 1, 2], ["a", "b", "c"])
    _saved(fig2, tmp_path / "pred.png")
    assert _no_pyplot_figures()


def test_error_histogram(tmp_path):
    rng = np.random.default_rng(0)
    errs = {"regression": 10 ** rng.normal(-1, 0.5, 300), "gtl": 10 ** rng.normal(-2.5, 0.5, 300)}
    errs["gtl"][0] = 0.0  # clipped onto the first bin, not lost
    fig = Figure()
    ax = fig.add_subplot()
    out = plot_error_histogram(ax, errs, threshold=0.01)
    assert ax.get_xscale() == "log"
    assert set(out["hist"]) == {"regression", "gtl"}
    assert out["threshold"].get_xdata()[0] == pytest.approx(0.01)
    heights = [p.get_path().vertices[:, 1].max() for p in out["hist"]["gtl"]]
    assert max(heights) > 0
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any(lab.startswith("gtl (") and "<= 0.01" in lab for lab in labels)
    _saved(fig, tmp_path / "hist.png")


def test_swingup(tmp_path, traj):
    t, _ = traj
    X = np.zeros((50, 4))
    X[:, 1] = np.linspace(0.3, math.pi, 50)
    X[:, 0] = 0.2 * np.sin(t)
    fig = Figure()
    ax = fig.add_subplot()
    l_th, l_x, ax2 = plot_swingup(ax, t, X)
    np.testing.assert_allclose(l_th.get_ydata(), X[:, 1])
    np.testing.assert_allclose(l_x.get_ydata(), X[:, 0])
    assert ax2 is not ax and ax2.get_ylabel() == "cart x [m]"
    _saved(fig, tmp_path / "swingup.png")


@pytest.fixture(scope="module")
def step():
    from gtl_pipeline.robots.legs_model import ModelCache
    from tests.walking_reference import walking_reference

    cache = ModelCache()
    return cache, walking_reference(cache.get(), L_T=21, T=0.8)


def test_walking_figures(tmp_path, step):
    cache, ref = step
    wm = cache.get()
    fig = Figure()
    ax1, ax2 = fig.subplots(1, 2)
    lines = plot_joint_angles(ax1, ref.t, ref.X)
    assert len(lines) == 12
    np.testing.assert_allclose(lines[3].get_ydata(), np.degrees(ref.X[:, 3]))
    sticks = plot_sagittal_stick_figure(ax2, wm.model, ref.X[:, :12], None, n_frames=4)
    assert len(sticks) == 4 * 4 + 1  # per frame: 2 leg chains + 2 soles; the swing sole path
    np.testing.assert_allclose(sticks[-1].get_ydata()[[0, -1]], 0.0, atol=1e-9)  # lifts off, lands
    # the stance sole is drawn at the origin, heel to toe, at every frame
    left_sole = sticks[2]
    np.testing.assert_allclose(left_sole.get_xdata(), [-0.1, 0.1], atol=1e-9)
    np.testing.assert_allclose(left_sole.get_ydata(), [0.0, 0.0], atol=1e-9)
    # the right foot ends at +step_length (last frame's right sole centre)
    right_sole = sticks[-2]
    assert np.mean(right_sole.get_xdata()) == pytest.approx(ref.tau["step_length"], abs=1e-6)
    # given base poses give the same picture
    ax3 = fig.add_subplot(3, 3, 9)
    same = plot_sagittal_stick_figure(ax3, wm, ref.X[:, :12], ref.extras["base_q"], n_frames=4)
    np.testing.assert_allclose(same[0].get_xydata(), sticks[0].get_xydata(), atol=1e-9)
    _saved(fig, tmp_path / "walk.png")


def test_step_figure(tmp_path, step):
    cache, ref = step
    fig = step_figure(ref.X, ref.T, ref.tau, model_cache=cache, extras=ref.extras)
    assert isinstance(fig, Figure) and len(fig.axes) == 3  # stick figure, its time colour bar, joints
    assert "step_length = 0.1 m" in fig._suptitle.get_text()
    _saved(fig, tmp_path / "talos_step.png")
    assert _no_pyplot_figures()
