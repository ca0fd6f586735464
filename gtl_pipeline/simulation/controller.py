"""The tracking controller of an exoskeleton: joint PD on the planned references, the planned torques
as feed-forward, clipped at the motors' torque limits.

    u = clip(u_plan + Kp (q_ref - q) + Kd (v_ref - v), -tau_max, tau_max)

It runs inside MuJoCo's actuators (one `general` servo per joint, `model.mjcf_from_pinocchio`):
gain Kp, bias (-Kp q - Kd qdot), control q_ref + (Kd v_ref + u_plan) / Kp, force range the torque
limit. The law is the one above, evaluated at every physics step (1 kHz) on the measured state,
and the damping term is integrated implicitly (`implicitfast`), which lets the stiff gains of a
position-controlled exoskeleton run at a 1 ms step.

Alone it has no base or balance feedback: the joints follow the plan, and the plan's own
dynamics (CoP inside the sole, friction) are what keep the robot up. `balance.BalanceFeedback`
adds that feedback as offsets to the position targets (on by default in `gtl simulate`). Gains are per joint of one
leg (hip yaw, hip roll, hip pitch, knee, ankle pitch, ankle roll), the same for both legs.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# N m / rad and N m s / rad per joint of one leg (chosen on the optimum of the centre task:
# docs/simulation.md; lower stiffness tracks worse and falls, higher damping chatters the ankle roll).
DEFAULT_KP = np.array([12000.0, 18000.0, 18000.0, 18000.0, 12000.0, 12000.0])
DEFAULT_KD = np.array([80.0, 120.0, 120.0, 120.0, 80.0, 80.0])


def _per_joint(g, default) -> np.ndarray:
    g = np.asarray(default if g is None else g, float).ravel()
    if g.size == 6:
        g = np.tile(g, 2)
    if g.size != 12 or np.any(g < 0) or not np.all(np.isfinite(g)):
        raise ValueError(f"gains: 6 (one leg) or 12 non-negative numbers, got {g.tolist()}")
    return g


@dataclass
class JointTracker:
    kp: np.ndarray  # [12]
    kd: np.ndarray  # [12]
    tau_max: np.ndarray  # [12]
    feedforward: bool = True

    @classmethod
    def default(cls, sim, kp=None, kd=None, feedforward: bool = True) -> "JointTracker":
        kp, kd = _per_joint(kp, DEFAULT_KP), _per_joint(kd, DEFAULT_KD)
        if np.any(kp <= 0):
            raise ValueError("kp: every stiffness must be > 0 (the servo's control is a position)")
        return cls(kp=kp, kd=kd, tau_max=np.asarray(sim.tau_max, float), feedforward=feedforward)

    def configure(self, sim) -> None:
        """Write the gains into the model's servos (force = kp * ctrl - kp * q - kd * qdot)."""
        m = sim.mj
        for j, a in enumerate(sim.act):
            m.actuator_gainprm[a, 0] = self.kp[j]
            m.actuator_biasprm[a, :3] = [0.0, -self.kp[j], -self.kd[j]]

    def controls(self, q_ref: np.ndarray, v_ref: np.ndarray, u_ff: np.ndarray) -> np.ndarray:
        """The servo controls [n, 12] of references [n, 12] (see the module docstring)."""
        u = u_ff if self.feedforward else 0.0 * u_ff
        return q_ref + (self.kd * v_ref + u) / self.kp

    def torque(self, q, v, q_ref, v_ref, u_ff) -> np.ndarray:
        """The law itself, on numpy arrays (what the servo applies; for checks and logs)."""
        u = self.kp * (q_ref - q) + self.kd * (v_ref - v) + (u_ff if self.feedforward else 0.0)
        return np.clip(u, -self.tau_max, self.tau_max)
