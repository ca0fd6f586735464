"""The swing-foot height profile shared by the NLP (CasADi symbols) and the validator (numpy)."""
from __future__ import annotations

import math

import numpy as np


WARPS = ("power", "rational")


def swing_profile(s, clearance, step_height=0.0, apex_timing=0.5, warp="power"):
    """(terrain line, required sole height) at the step fraction s in [0, 1] (numpy or CasADi).

    Terrain line ``h (2 b(s) - 1)``, ``b = 3 s^2 - 2 s^3`` (from -h to +h with zero end slopes: a
    smoothed stair edge); clearance profile ``c (4 w (1 - w))^2`` on a warped time w(s) with
    w(apex_timing) = 1/2, so that the peak is at s = apex_timing:

    * ``power`` (the earlier definition): ``w = s^gamma``, ``gamma = ln 0.5 / ln apex_timing``. Its
      slope vanishes at both ends for apex_timing in (0.25, 0.75), but for apex_timing < 1/2 the
      required height rises as s^(2 gamma) (s^1.15 at 0.3): no finite acceleration of a sole that
      lifts off at rest follows it, and the validator's samples just after lift-off fail by a few mm
      between the NLP's points (docs/walking.md).
    * ``rational``: ``w = s / (s + kappa (1 - s))``, ``kappa = apex / (1 - apex)``: w' finite and
      positive at both ends, so the required height is O(s^2) at lift-off and O((1 - s)^2) at
      touchdown for every apex_timing in (0, 1); the same profile as ``power`` at apex 1/2.

    Works element-wise on numpy arrays when every argument is numeric, otherwise on CasADi
    expressions (s numeric there)."""
    if warp not in WARPS:
        raise ValueError(f"swing_profile: warp must be one of {WARPS}, got {warp!r}")
    numeric = all(isinstance(x, (int, float, np.floating, np.ndarray)) for x in (s, clearance, step_height, apex_timing))
    b = 3 * s ** 2 - 2 * s ** 3
    line = step_height * (2 * b - 1)
    if warp == "rational":
        kappa = apex_timing / (1 - apex_timing)
        w = s / (s + kappa * (1 - s))
    elif numeric:
        s_arr = np.clip(np.asarray(s, float), 1e-300, 1.0)
        w = np.exp(math.log(0.5) / math.log(float(apex_timing)) * np.log(s_arr))
    else:
        import casadi as ca

        gamma = math.log(0.5) / ca.log(apex_timing) if not isinstance(apex_timing, (int, float)) \
            else math.log(0.5) / math.log(apex_timing)
        w = ca.exp(gamma * math.log(max(float(s), 1e-300))) if isinstance(s, (int, float)) else ca.exp(gamma * ca.log(s))
    return line, line + clearance * (4 * w * (1 - w)) ** 2


def corner_margin_profile(s: float, margin: float, fade: float = 0.1) -> float:
    """Lower bound [m] of the swing sole's corner heights above the terrain line at phase s (option
    corner_margin): the margin, faded linearly to 0 over the last `fade` of the step (the sole
    lands flat at s = 1)."""
    return float(margin) * min(1.0, max(0.0, (1.0 - float(s)) / fade))
