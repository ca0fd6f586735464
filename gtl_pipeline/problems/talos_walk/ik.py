"""Whole-leg inverse kinematics of a single-support pose (the walking problem's cold guess, and the
tests' synthetic reference step): left sole at the origin, right sole at a target, level base at a
given height, centre of mass above a given ground point."""
from __future__ import annotations

import numpy as np
import pinocchio as pin

from gtl_pipeline.robots.legs_model import WalkingModel


def stance_ik(wm: WalkingModel, q0: np.ndarray, right_target: pin.SE3, base_z: float, com_xy: np.ndarray,
              iters: int = 50, tol: float = 1e-11) -> np.ndarray:
    """Newton iterations from q0 on the 17 pose residuals; RuntimeError when they do not converge."""
    model, data = wm.model, wm.data
    q = q0.copy()
    for _ in range(iters):
        pin.forwardKinematics(model, data, q)
        pin.updateFramePlacements(model, data)
        pin.computeJointJacobians(model, data, q)
        Ml, Mr = data.oMf[wm.left], data.oMf[wm.right]
        err_l = pin.log6(Ml).vector
        err_r = pin.log6(right_target.inverse() * Mr).vector
        Rb = data.oMi[1].rotation
        err_b = pin.log3(Rb)
        com = pin.centerOfMass(model, data, q)
        err = np.concatenate([err_l, err_r, err_b, [data.oMi[1].translation[2] - base_z], com[:2] - com_xy])
        if np.max(np.abs(err)) < tol:
            return q
        Jl = pin.Jlog6(Ml) @ pin.getFrameJacobian(model, data, wm.left, pin.LOCAL)
        Jr = pin.Jlog6(right_target.inverse() * Mr) @ pin.getFrameJacobian(model, data, wm.right, pin.LOCAL)
        Jb = np.zeros((3, model.nv))
        Jb[:, 3:6] = pin.Jlog3(Rb)
        Jz = np.zeros((1, model.nv))
        Jz[0, :3] = Rb[2, :]
        Jc = pin.jacobianCenterOfMass(model, data, q)[:2]
        J = np.vstack([Jl, Jr, Jb, Jz, Jc])
        dq = -np.linalg.solve(J, err)
        q = pin.integrate(model, q, dq)
    raise RuntimeError(f"IK did not converge (residual {np.max(np.abs(err)):.2e})")
