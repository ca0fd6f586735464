"""Collocation schemes of second-order systems on knot values (q, v, a): defects and interpolant.

A scheme is the transcription apart from the model: how knots are tied together and what the
trajectory is between them. Problems choose one by name (`problem.scheme`); a new scheme is one
class here and one line in SCHEMES. Everything works on CasADi expressions and numpy arrays.

* ``linear_acceleration``: a linear between knots, so v is quadratic and q cubic, integrated
  exactly. q is then a C2 piecewise cubic on the knot grid: the span of a uniform cubic B-spline.
* ``trapezoidal``: v linear between knots and q its integral; a_k lives at the knots only (the
  interpolant's acceleration is (a_k + a_k+1) / 2 on interval k).
"""
from __future__ import annotations

from typing import ClassVar

import numpy as np


class Scheme:
    name: ClassVar[str]

    def defects(self, q0, v0, a0, q1, v1, a1, h):
        """(position defect, velocity defect) of one interval of length h: both 0 when consistent."""
        raise NotImplementedError

    def interp(self, q0, v0, a0, q1, v1, a1, h, s):
        """(q, v, a) of the interpolant at the fraction s in [0, 1] of the interval."""
        raise NotImplementedError


class LinearAcceleration(Scheme):
    name = "linear_acceleration"

    def defects(self, q0, v0, a0, q1, v1, a1, h):
        return q1 - q0 - h * v0 - h * h / 6 * (2 * a0 + a1), v1 - v0 - h / 2 * (a0 + a1)

    def interp(self, q0, v0, a0, q1, v1, a1, h, s):
        da = a1 - a0
        qs = q0 + h * (s * v0 + h * (s * s / 2 * a0 + s ** 3 / 6 * da))
        vs = v0 + h * (s * a0 + s * s / 2 * da)
        return qs, vs, a0 + s * da


class Trapezoidal(Scheme):
    name = "trapezoidal"

    def defects(self, q0, v0, a0, q1, v1, a1, h):
        return q1 - q0 - h / 2 * (v0 + v1), v1 - v0 - h / 2 * (a0 + a1)

    def interp(self, q0, v0, a0, q1, v1, a1, h, s):
        dv = v1 - v0
        return q0 + h * (s * v0 + s * s / 2 * dv), v0 + s * dv, dv / h


SCHEMES: dict[str, type[Scheme]] = {c.name: c for c in (LinearAcceleration, Trapezoidal)}


def get_scheme(name: str) -> Scheme:
    if name not in SCHEMES:
        raise KeyError(f"unknown scheme {name!r} (known: {', '.join(SCHEMES)})")
    return SCHEMES[name]()


def sample_grid(L_T: int, N: int) -> tuple[np.ndarray, np.ndarray]:
    """Interval index and fraction of L_T uniform samples over N intervals."""
    s = np.linspace(0.0, 1.0, L_T) * N
    k = np.minimum(np.floor(s).astype(int), N - 1)
    return k, s - k
