"""A simulated walk as an MCAP file for Foxglove (storage/mcap_walks.py writes it): the floating base
from the simulator, every link's transform from the measured joint angles, and the URDF of the same
model (primitive geometry: nothing to resolve on the viewer's side)."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pinocchio as pin

from gtl_pipeline.robots import talos

from .model import SimModel, _body_link_names, urdf_from_pinocchio
from .walk import WalkLog


def _xyzquat(M: pin.SE3) -> np.ndarray:
    return pin.SE3ToXYZQUAT(M)  # x, y, z, qx, qy, qz, qw


def link_transforms(sim: SimModel, q: np.ndarray) -> tuple[list, list]:
    """(joint transforms [(parent link, child link, [n, 7])], fixed transforms [(parent, child, [7])])
    of the URDF of `urdf_from_pinocchio`, at the joint positions q [n, 12] (LEG_JOINT_NAMES order)."""
    pm = sim.pin_model
    links = _body_link_names(pm)
    col = {n: i for i, n in enumerate(talos.LEG_JOINT_NAMES)}
    moving = []
    for j in range(2, pm.njoints):
        kind = pm.joints[j].shortname()[-1].lower()
        axis = {"x": np.array([1.0, 0, 0]), "y": np.array([0, 1.0, 0]), "z": np.array([0, 0, 1.0])}[kind]
        M0 = pm.jointPlacements[j]
        poses = np.stack([_xyzquat(M0 * pin.SE3(pin.exp3(axis * a), np.zeros(3))) for a in q[:, col[pm.names[j]]]])
        moving.append((links[int(pm.parents[j])], links[j], poses))
    fixed = []
    for fname in (talos.LEFT_SOLE_FRAME, talos.RIGHT_SOLE_FRAME):
        f = pm.frames[pm.getFrameId(fname)]
        fixed.append((links[int(f.parentJoint)], fname, _xyzquat(f.placement)))
    return moving, fixed


def write_walk(path: str | os.PathLike, log: WalkLog, sim: SimModel, summary: dict | None = None, *,
               every: int = 2, overwrite: bool = True) -> Path:
    """The walk's MCAP, one sample in `every` of the log (the log samples at 200 Hz)."""
    from storage.mcap_walks import write_walk_mcap

    sl = slice(None, None, max(1, int(every)))
    q = log.q[sl]
    moving, fixed = link_transforms(sim, q)
    links = _body_link_names(sim.pin_model)
    return write_walk_mcap(
        path, t=log.t[sl], joint_names=log.joint_names, q=q, v=log.v[sl], effort=log.torque[sl],
        base_link=links[sim.pin_model.getJointId(talos.BASE_JOINT_NAME)], base_pose=log.base_q[sl],
        urdf=urdf_from_pinocchio(sim.pin_model), joint_transforms=moving, fixed_transforms=fixed,
        reference=log.q_ref[sl], step=log.step_index[sl], summary=summary, overwrite=overwrite)
