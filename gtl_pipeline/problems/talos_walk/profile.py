"""The swing-foot height profile shared by the NLP (CasADi symbols) and the validator (numpy)."""
from __future__ import annotations

import math

import numpy as np


def swing_profile(s, clearance, step_height=0.0, apex_timing=0.5):
    """(terrain line, required sole height) at the step fraction s in [0, 1] (numpy or CasADi).

    Terrain line ``h (2 b(s) - 1)``, ``b = 3 s^2 - 2 s^3`` (from -h to +h with zero end slopes: a
    smoothed stair edge); clearance profile ``c (4 w (1 - w))^2`` on the warped time
    ``w = s^gamma``, ``gamma = ln 0.5 / ln apex_timing``: its peak is at s = apex_timing and its
    slope vanishes at both ends for apex_timing in (0.25, 0.75) (solver-notes: a profile with
    zero end slopes converges with the number of knots).  Works element-wise on numpy arrays
    when every argument is numeric, otherwise on CasADi expressions (s numeric there)."""
    numeric = all(isinstance(x, (int, float, np.floating, np.ndarray)) for x in (s, clearance, step_height, apex_timing))
    b = 3 * s ** 2 - 2 * s ** 3
    line = step_height * (2 * b - 1)
    if numeric:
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
