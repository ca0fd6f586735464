"""A strip of frames of one walk, as a PNG: MuJoCo's offscreen renderer where an OpenGL context can be
made (MUJOCO_GL=egl headless, or osmesa), else a side-view stick figure drawn with matplotlib."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .model import SimModel
from .walk import WalkLog


def frame_indices(log: WalkLog, n_frames: int) -> np.ndarray:
    return np.linspace(0, len(log.t) - 1, n_frames).round().astype(int)


def _qpos(sim: SimModel, log: WalkLog, i: int) -> np.ndarray:
    qpos = np.zeros(sim.mj.nq)
    b = log.base_q[i]
    qpos[:3] = b[:3]
    qpos[3:7] = [b[6], b[3], b[4], b[5]]
    qpos[sim.qadr] = log.q[i]
    return qpos


def render_frames(sim: SimModel, log: WalkLog, n_frames: int = 8, width: int = 320, height: int = 400):
    """RGB frames [n, h, w, 3] from MuJoCo's renderer (raises where no OpenGL context can be made)."""
    import mujoco

    os.environ.setdefault("MUJOCO_GL", "egl")
    d = mujoco.MjData(sim.mj)
    r = mujoco.Renderer(sim.mj, height, width)
    cam = mujoco.MjvCamera()
    cam.distance, cam.elevation, cam.azimuth = 2.4, -8.0, 105.0
    frames = []
    try:
        for i in frame_indices(log, n_frames):
            d.qpos[:] = _qpos(sim, log, i)
            mujoco.mj_forward(sim.mj, d)
            cam.lookat[:] = [d.qpos[0], d.qpos[1], 0.6]
            r.update_scene(d, camera=cam)
            frames.append(r.render().copy())
    finally:
        r.close()
    return np.stack(frames)


def stick_figure(ax, sim: SimModel, log: WalkLog, i: int, color="C0") -> None:
    """Side view (x-z) of the legs at sample i on a given Axes (Pinocchio forward kinematics)."""
    import pinocchio as pin

    pm, data = sim.pin_model, sim.pin_model.createData()
    b = log.base_q[i]
    q = np.concatenate([b, np.zeros(12)])
    idx = [pm.joints[pm.getJointId(n)].idx_q for n in log.joint_names]
    q[idx] = log.q[i]
    pin.framesForwardKinematics(pm, data, q)
    for side in ("left", "right"):
        chain = [1] + [pm.getJointId(f"leg_{side}_{k}_joint") for k in (1, 4, 5)]
        pts = [data.oMi[j].translation for j in chain]
        pts.append(data.oMf[pm.getFrameId(f"{side}_sole_link")].translation)
        pts = np.array(pts)
        ax.plot(pts[:, 0], pts[:, 2], "-o", color=color, ms=2, lw=2 if side == "left" else 1, alpha=0.9)


def write_strip(path: str | os.PathLike, sim: SimModel, log: WalkLog, n_frames: int = 8, title: str = "",
                backend: str = "auto") -> tuple[Path, str]:
    """PNG strip of one walk; returns (path, backend used: 'mujoco' or 'matplotlib')."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames, used = None, "matplotlib"
    if backend in ("auto", "mujoco"):
        try:
            frames, used = render_frames(sim, log, n_frames), "mujoco"
        except Exception:
            if backend == "mujoco":
                raise
    idx = frame_indices(log, n_frames)
    if frames is not None:
        fig, axes = plt.subplots(1, n_frames, figsize=(1.6 * n_frames, 2.3))
        for ax, img, i in zip(axes, frames, idx):
            ax.imshow(img)
            ax.set_axis_off()
            ax.set_title(f"t={log.t[i]:.1f} s, step {int(log.step_index[i]) + 1}, x={log.base_q[i, 0]:.2f} m", fontsize=7)
    else:
        fig, ax = plt.subplots(figsize=(1.6 * n_frames, 2.3))
        for k, i in enumerate(idx):
            stick_figure(ax, sim, log, i, color=plt.cm.viridis(k / max(1, n_frames - 1)))
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("z [m]")
    if title:
        fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path), used
