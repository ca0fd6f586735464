"""Walking-step figures (Talos legs): joint angles, a sagittal stick figure, and the combined figure
used for ``docs/img/talos_step.png``."""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import pinocchio as pin
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from gtl_pipeline.plotting.report_figures import plot_task_map
from gtl_pipeline.robots import LEG_JOINT_NAMES, SOLE_HALF_LENGTH
from gtl_pipeline.robots.legs_model import N_JOINTS, ModelCache, WalkingModel, base_pose_from_stance

from .morphology import morphology


def _short(name: str) -> str:
    # leg_left_4_joint -> L4
    parts = name.split("_")
    if len(parts) >= 3 and parts[0] == "leg":
        return f"{parts[1][0].upper()}{parts[2]}"
    return name


def plot_joint_angles(ax: Axes, t, X, joint_names: Sequence[str] | None = None, legs: str = "both", **style):
    """Joint angles (first 12 columns of X) in degrees; left leg solid, right leg dashed.

    ``legs``: 'both', 'left' or 'right'. Returns the Line2D list.
    """
    t, X = np.asarray(t, float), np.asarray(X, float)
    names = list(joint_names) if joint_names is not None else list(LEG_JOINT_NAMES)
    idx = {"both": range(N_JOINTS), "left": range(6), "right": range(6, 12)}[legs]
    lines = []
    for i in idx:
        ls = "-" if i < 6 else "--"
        lines += ax.plot(t, np.degrees(X[:, i]), ls=ls, color=f"C{i % 6}", label=_short(names[i]), **style)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("joint angle [deg]")
    ax.legend(ncol=4, fontsize="x-small", loc="best")
    return lines


def _as_walking_model(model) -> WalkingModel:
    return model if isinstance(model, WalkingModel) else WalkingModel(model)


def leg_points(wm: WalkingModel, q_full: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World positions [7, 3] (base, 6 joints, sole) of the left and the right leg chains."""
    model, data = wm.model, wm.data
    pin.framesForwardKinematics(model, data, q_full)
    base = data.oMi[1].translation
    chains = []
    for side, sole in ((range(0, 6), wm.left), (range(6, 12), wm.right)):
        pts = [base] + [data.oMi[model.getJointId(LEG_JOINT_NAMES[i])].translation for i in side]
        pts.append(data.oMf[sole].translation)
        chains.append(np.array(pts))
    return chains[0], chains[1]


def plot_sagittal_stick_figure(ax: Axes, model, q_joints_samples, base_q_or_None=None, n_frames: int = 6,
                               cmap: str = "viridis", x_spread: float = 0.0, show_ground: bool = True,
                               show_swing_path: bool = True):
    """Stick figure of both legs in the x-z plane at ``n_frames`` evenly spaced samples.

    ``model``: a Pinocchio model of the legs (or a WalkingModel). ``base_q_or_None``: [L, 7] base
    poses; None puts the left sole flat at the origin (base from forward kinematics). The stance (left)
    leg is drawn solid, the swing (right) leg dashed, colour = time; soles as heel-toe segments.
    ``x_spread`` shifts successive frames horizontally (0: overlaid). ``show_swing_path`` adds the
    path of the right sole centre over all samples (last line). Returns the Line2D list.
    """
    wm = _as_walking_model(model)
    Q = np.asarray(q_joints_samples, float)[:, :N_JOINTS]
    L = Q.shape[0]
    idx = np.unique(np.linspace(0, L - 1, max(1, n_frames)).round().astype(int))
    colors = colormaps[cmap](np.linspace(0.0, 0.9, len(idx)))
    lines = []
    for j, (k, col) in enumerate(zip(idx, colors)):
        bq = base_pose_from_stance(wm, Q[k]) if base_q_or_None is None else np.asarray(base_q_or_None, float)[k]
        q = wm.full_q(bq, Q[k])
        left, right = leg_points(wm, q)
        dx = j * x_spread
        for pts, ls in ((left, "-"), (right, "--")):
            lines += ax.plot(pts[:, 0] + dx, pts[:, 2], ls=ls, marker="o", ms=2.5, color=col, lw=1.6)
        for fid in (wm.left, wm.right):
            M = wm.data.oMf[fid]
            heel_toe = np.array([M.act(np.array([s * SOLE_HALF_LENGTH, 0.0, 0.0])) for s in (-1, 1)])
            lines += ax.plot(heel_toe[:, 0] + dx, heel_toe[:, 2], color=col, lw=3, solid_capstyle="butt")
    if show_swing_path and x_spread == 0.0:
        path = []
        for k in range(L):
            bq = base_pose_from_stance(wm, Q[k]) if base_q_or_None is None else np.asarray(base_q_or_None, float)[k]
            pin.framesForwardKinematics(wm.model, wm.data, wm.full_q(bq, Q[k]))
            path.append(wm.data.oMf[wm.right].translation.copy())
        path = np.array(path)
        lines += ax.plot(path[:, 0], path[:, 2], color="0.3", lw=0.8, ls=":")
    if show_ground:
        ax.axhline(0.0, color="0.4", lw=1)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("z [m]")
    return lines


def step_figure(X, T, tau: Mapping[str, float] | None = None, model=None, U=None, extras=None,
                n_frames: int = 6, title: str | None = None, model_cache: ModelCache | None = None,
                figsize=(11, 4.2)) -> Figure:
    """Stick figure (left) + joint angles (right) of one walking step, as a new Figure (no pyplot).

    ``model`` defaults to the Pinocchio model of ``tau``'s morphology (thigh/shank scale, payload).
    ``extras['base_q']`` is used for the base if present. Save with ``fig.savefig(path)``.
    """
    X = np.asarray(X, float)
    T = float(T)
    tau = dict(tau or {})
    if model is None:
        model = (model_cache or ModelCache()).get(**morphology(tau or {}))
    base_q = None if not extras or extras.get("base_q") is None else extras["base_q"]
    fig = Figure(figsize=figsize, layout="constrained")
    ax_stick, ax_q = fig.subplots(1, 2, width_ratios=[1.0, 1.3])
    plot_sagittal_stick_figure(ax_stick, model, X[:, :N_JOINTS], base_q, n_frames=n_frames)
    ax_stick.set_title("sagittal view (stance leg solid, swing leg dashed)", fontsize="small")
    sm = ScalarMappable(norm=Normalize(0.0, T / 0.9), cmap="viridis")  # frames use 0..0.9 of the map
    cb = fig.colorbar(sm, ax=ax_stick, shrink=0.7, pad=0.01)
    cb.set_label("t [s]")
    cb.ax.set_ylim(0.0, T)
    t = np.linspace(0.0, T, X.shape[0])
    plot_joint_angles(ax_q, t, X)
    ax_q.set_title("joint angles", fontsize="small")
    if title is None and tau:
        keys = [k for k in ("step_length", "step_width", "clearance") if k in tau]
        title = ", ".join(f"{k} = {tau[k]:.3g} m" for k in keys) + f", T = {T:.2f} s"
    if title:
        fig.suptitle(title, fontsize="medium")
    return fig


def trajectory_figure(X, T, tau: Mapping[str, float], U=None, extras=None) -> Figure:
    """The bundle's figure of one stored or predicted step (`gtl plot --shard`)."""
    return step_figure(X, T, tau, U=U, extras=extras)


def plot_jump_map(ax: Axes, rows, cols, value, ok, jumps=(), unresolved=(), row_label="duration [s]",
                  col_label="pelvis_sway", cmap="viridis", outcome=None):
    """The walking map duration x pelvis_sway on ``ax``: `plotting.report_figures.plot_task_map`
    with the walking axes' labels (cells without an optimum grey, jumps red cell edges, unresolved
    candidates dashed orange; talos_walk/jumps.py). Returns the mappable (for a colorbar)."""
    return plot_task_map(ax, rows, cols, value, ok, jumps, unresolved, row_label=row_label, col_label=col_label,
                         cmap=cmap, outcome=outcome)


def plot_jump_sweep(ax: Axes, x, y, ok=None, jumps=(), xlabel="", ylabel="", **style):
    """A 1-D sweep of an optimum's feature (the paper's Fig. 4): converged values as dots, the
    non-converged ones as grey crosses on the axis, jumps as dashed red lines. Returns the Line2D."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(y) if ok is None else np.asarray(ok, bool)
    line = ax.plot(x[ok], y[ok], ".", ms=4, color=style.pop("color", "C0"), **style)
    if (~ok).any():
        ax.plot(x[~ok], np.full((~ok).sum(), np.nanmin(y[ok]) if ok.any() else 0.0), "x", color="0.5", ms=4,
                label="no optimum")
    for xj in jumps:
        ax.axvline(xj, color="C3", lw=0.8, ls="--")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    return line
