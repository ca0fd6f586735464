"""Cart-pole swing-up figure."""
from __future__ import annotations

import math

import numpy as np
from matplotlib.axes import Axes


def plot_swingup(ax: Axes, t, X, label: str | None = None, **style):
    """Pole angle (left axis, with the +-pi upright targets) and cart position (right, twin axis).

    X columns: [x, theta, x_dot, theta_dot]. Returns ``(theta_line, x_line, twin_axes)``.
    """
    t, X = np.asarray(t, float), np.asarray(X, float)
    suffix = f" ({label})" if label else ""
    (l_th,) = ax.plot(t, X[:, 1], color=style.pop("color", "C0"), label="pole angle" + suffix, **style)
    for s in (-1, 1):
        ax.axhline(s * math.pi, color="0.6", ls=":", lw=1)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("theta [rad]")
    ax2 = ax.twinx()
    (l_x,) = ax2.plot(t, X[:, 0], color="C1", ls="--", label="cart x" + suffix, **style)
    ax2.set_ylabel("cart x [m]")
    ax.legend(handles=[l_th, l_x], loc="best", fontsize="small")
    return l_th, l_x, ax2


def trajectory_figure(X, T, tau, U=None, extras=None):
    """The bundle's figure of one stored or predicted swing-up (`gtl plot --shard`)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 3.5), layout="constrained")
    plot_swingup(fig.subplots(), np.linspace(0, float(T), len(X)), X)
    fig.suptitle(", ".join(f"{k}={v:.3g}" for k, v in tau.items()), fontsize="small")
    return fig
