"""Pinocchio models of the Talos legs, cached per morphology, with the ids and limits checks need.

Shared by the walking validator and the walking figures; the CasADi translation of the same tree
is `casadi_dynamics.SymbolicModel`.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import pinocchio as pin

from .talos import LEFT_SOLE_FRAME, LEG_JOINT_NAMES, RIGHT_SOLE_FRAME, load_talos_legs

N_JOINTS = len(LEG_JOINT_NAMES)


def _default_loader(**kw) -> pin.Model:
    return load_talos_legs(**kw)


class WalkingModel:
    """A Pinocchio model of the legs plus what the checks need (ids, limits, data)."""

    def __init__(self, model: pin.Model):
        self.model = model
        self.data = model.createData()
        if model.nq != 7 + N_JOINTS or model.nv != 6 + N_JOINTS:
            raise ValueError(f"expected a free-flyer model with 12 joints, got nq={model.nq}, nv={model.nv}")
        self.left = model.getFrameId(LEFT_SOLE_FRAME)
        self.right = model.getFrameId(RIGHT_SOLE_FRAME)
        for name, fid in ((LEFT_SOLE_FRAME, self.left), (RIGHT_SOLE_FRAME, self.right)):
            if fid >= model.nframes:
                raise ValueError(f"frame {name!r} not in the model")
        jids = [model.getJointId(n) for n in LEG_JOINT_NAMES]
        if any(j >= model.njoints for j in jids):
            missing = [n for n, j in zip(LEG_JOINT_NAMES, jids) if j >= model.njoints]
            raise ValueError(f"joints {missing} not in the model")
        self.idx_q = np.array([model.joints[j].idx_q for j in jids])
        self.idx_v = np.array([model.joints[j].idx_v for j in jids])
        self.q_lower = np.asarray(model.lowerPositionLimit)[self.idx_q].copy()
        self.q_upper = np.asarray(model.upperPositionLimit)[self.idx_q].copy()
        self.v_limit = np.asarray(model.velocityLimit)[self.idx_v].copy()
        self.tau_limit = np.asarray(model.effortLimit)[self.idx_v].copy()
        self.mass = float(sum(model.inertias[i].mass for i in range(model.njoints)))

    def full_q(self, base_q: np.ndarray, qj: np.ndarray) -> np.ndarray:
        q = np.zeros(self.model.nq)
        q[:7] = base_q
        q[self.idx_q] = qj
        return q

    def full_v(self, base_v: np.ndarray, vj: np.ndarray) -> np.ndarray:
        v = np.zeros(self.model.nv)
        v[:6] = base_v
        v[self.idx_v] = vj
        return v


class ModelCache:
    """Pinocchio models keyed by morphology (thigh scale, shank scale, payload)."""

    def __init__(self, loader: Callable[..., pin.Model] | None = None, maxsize: int = 64):
        self.loader = loader or _default_loader
        self.maxsize = maxsize
        self._models: dict[tuple, WalkingModel] = {}

    @staticmethod
    def key(morph: dict) -> tuple:
        k = tuple(round(float(morph[k]), 9) for k in ("thigh_scale", "shank_scale", "payload_kg"))
        ub, legs = morph.get("upper_body"), morph.get("patient_legs")
        k = k if ub is None else k + tuple(round(float(x), 9) for x in ub)
        return k if legs is None else k + ("patient_legs",) + tuple(round(float(x), 9) for x in legs)

    def get(self, thigh_scale: float = 1.0, shank_scale: float = 1.0, payload_kg: float = 0.0,
            upper_body: tuple | None = None, patient_legs: tuple | None = None) -> "WalkingModel":
        """The model of one morphology (the arguments of `talos.load_talos_legs`)."""
        k = self.key({"thigh_scale": thigh_scale, "shank_scale": shank_scale, "payload_kg": payload_kg,
                      "upper_body": upper_body, "patient_legs": patient_legs})
        if k not in self._models:
            if len(self._models) >= self.maxsize:
                self._models.pop(next(iter(self._models)))
            kw = {"thigh_scale": k[0], "shank_scale": k[1], "payload_kg": k[2]}
            if upper_body is not None:
                kw["upper_body"] = k[3:9]
            if patient_legs is not None:
                kw["patient_legs"] = k[-2:]
            self._models[k] = WalkingModel(self.loader(**kw))
        return self._models[k]

    def __len__(self):
        return len(self._models)


_IDENTITY_BASE = np.array([0.0, 0, 0, 0, 0, 0, 1])


def base_pose_from_stance(wm: WalkingModel, qj: np.ndarray) -> np.ndarray:
    """Free-flyer configuration (xyz, quat xyzw) that puts the left sole flat at the origin."""
    model, data = wm.model, wm.data
    q = wm.full_q(_IDENTITY_BASE, qj)
    pin.framesForwardKinematics(model, data, q)
    return pin.SE3ToXYZQUAT(data.oMf[wm.left].inverse())
