"""Independent numpy re-check of a cart-pole swing-up trajectory.

The dynamics are re-derived here from the Lagrangian (point mass ``m`` at distance ``l`` on a cart
of mass ``M``, ``theta = 0`` hanging down, tip at ``(x + l sin theta, -l cos theta)``):

    (M + m) x''          + m l cos(theta) theta'' - m l sin(theta) theta'^2 = u
    m l cos(theta) x''   + m l^2 theta''          + m g l sin(theta)        = 0

and solved as a 2x2 linear system at every sample (no shared code with the CasADi transcription).

States ``X [L_T, 4] = [x, theta, x_dot, theta_dot]`` at uniform times ``t_k = k T / (L_T - 1)``;
control ``U [L_T, 1]`` (cart force). Derivative scheme: ``numpy.gradient(X, h, edge_order=2)``
(central second-order differences inside, second-order one-sided at the ends). Residuals:

* ``kinematic_residual`` [m/s or rad/s]: ``max |d/dt [x, theta] - [x_dot, theta_dot]|``
* ``ode_residual`` [m/s^2 or rad/s^2] (needs U): ``max |d/dt [x_dot, theta_dot] - f(X, U)|``
* ``underactuation_residual`` [rad/s^2] (predictions without U): the cart force is implied by the
  first equation from the differentiated velocities, the pole equation must then hold:
  ``|theta'' + (cos(theta) x'' + g sin(theta)) / l|``.

All the FD errors are O(h^2 x''') so the default tolerances are relative: a residual is divided by
``max(1, max_k |velocity|)`` or ``max(1, max_k |acceleration|)``; each is reported as its max over
the samples (``NAME``) and its RMS over the samples (``NAME_rms``); ``details`` has ``NAME_abs``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

from gtl_pipeline.validation.base import Validator
from gtl_pipeline.validation.report import Tolerances, ValidationReport

from .problem import G, OPTIONS

# Problem constants that are not task parameters (the problem's defaults; a run's config overrides them).
DEFAULT_CONSTANTS = {k: OPTIONS[k] for k in ("cart_mass", "force_max", "track_half_length")}


@dataclass(frozen=True)
class SwingupTolerances(Tolerances):
    kind = "swingup"
    # residuals relative to the velocity / acceleration scale (see module doc): the max over the
    # samples (catches a local error; HS solutions reach ~0.02 where the force saturates, since the
    # control is quadratic between knots) and the RMS over the samples (catches a global model error)
    kinematic_residual: float = 0.05
    kinematic_residual_rms: float = 0.01
    ode_residual: float = 0.05
    ode_residual_rms: float = 0.01
    underactuation_residual: float = 0.05
    underactuation_residual_rms: float = 0.01
    initial_state: float = 1e-4             # m, rad, m/s, rad/s: start at rest at initial_angle, x = 0
    final_state: float = 1e-3               # end upright (theta = +-pi) at rest at x = 0
    # bounds: the transcription enforces them at collocation points only; the L_T-sample interpolants
    # overshoot between them by O(h^2) (measured: 0.27 N over 20 N, 0.5 mm over the track end)
    force_bound: float = 0.5                # N above force_max
    track_bound: float = 2e-3               # m beyond track_half_length
    duration: float = 1e-6                  # s outside [T_min, T_max]


def cartpole_accelerations(X: np.ndarray, u: np.ndarray, m: float, l: float, M: float) -> np.ndarray:
    """[x'', theta''] per sample by solving the 2x2 mass-matrix system (numpy, vectorised)."""
    th, dth = X[:, 1], X[:, 3]
    s, c = np.sin(th), np.cos(th)
    A = np.empty((len(th), 2, 2))
    A[:, 0, 0] = M + m
    A[:, 0, 1] = A[:, 1, 0] = m * l * c
    A[:, 1, 1] = m * l * l
    b = np.stack([u + m * l * s * dth**2, -m * G * l * s], axis=1)
    return np.linalg.solve(A, b[..., None])[..., 0]


def simulate_cartpole(x0, u_of_t, T: float, L_T: int, m: float, l: float, M: float, substeps: int = 10):
    """RK4 simulation sampled at L_T uniform times (for tests / references). Returns X [L_T, 4], U [L_T]."""
    t = np.linspace(0.0, T, L_T)
    X = np.zeros((L_T, 4))
    X[0] = x0
    f = lambda x, tt: np.concatenate([x[2:], cartpole_accelerations(x[None], np.array([u_of_t(tt)]), m, l, M)[0]])  # noqa: E731
    for k in range(L_T - 1):
        x, dt = X[k].copy(), (t[k + 1] - t[k]) / substeps
        for j in range(substeps):
            tt = t[k] + j * dt
            k1 = f(x, tt)
            k2 = f(x + dt / 2 * k1, tt + dt / 2)
            k3 = f(x + dt / 2 * k2, tt + dt / 2)
            k4 = f(x + dt * k3, tt + dt)
            x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        X[k + 1] = x
    return X, np.array([u_of_t(tt) for tt in t])


def _residual(viol, details, name, r, scale):
    """r [L_T, k] absolute residuals: record the relative max and RMS (of the per-sample max)."""
    per = np.max(np.abs(r), axis=1)
    details[name + "_abs"] = float(per.max())
    viol[name] = float(per.max()) / scale
    viol[name + "_rms"] = float(np.sqrt(np.mean(per**2))) / scale


def validate_swingup_trajectory(tau: Mapping[str, float], X, T, U=None, constants: Mapping | None = None,
                                tol: SwingupTolerances | Mapping | None = None) -> ValidationReport:
    """Re-check one swing-up trajectory (stored: X, T, U; prediction: X, T)."""
    tol = SwingupTolerances.from_dict(tol)
    const = {**DEFAULT_CONSTANTS, **{k: v for k, v in (constants or {}).items() if k in DEFAULT_CONSTANTS}}
    X = np.asarray(X, dtype=float)
    T = float(np.asarray(T).reshape(()))
    if X.ndim != 2 or X.shape[1] != 4 or X.shape[0] < 3:
        raise ValueError(f"X must be [L_T >= 3, 4], got {X.shape}")
    if not np.all(np.isfinite(X)) or not math.isfinite(T) or T <= 0:
        return ValidationReport.from_checks({"finite": math.inf}, {"finite": 0.0}, {"T": T})
    m, l, M = float(tau["pole_mass"]), float(tau["pole_length"]), float(const["cart_mass"])
    L = X.shape[0]
    h = T / (L - 1)
    dX = np.gradient(X, h, axis=0, edge_order=2)
    viol: dict[str, float] = {}
    details: dict[str, float] = {"T": T}

    vel_scale = max(1.0, float(np.max(np.abs(X[:, 2:]))))
    _residual(viol, details, "kinematic_residual", dX[:, :2] - X[:, 2:], vel_scale)

    acc_fd = dX[:, 2:]
    if U is not None:
        u = np.asarray(U, dtype=float).reshape(L, -1)[:, 0]
        acc = cartpole_accelerations(X, u, m, l, M)
        scale = max(1.0, float(np.max(np.abs(acc))))
        _residual(viol, details, "ode_residual", acc_fd - acc, scale)
        viol["force_bound"] = max(0.0, float(np.max(np.abs(u))) - const["force_max"])
        details["max_force"] = float(np.max(np.abs(u)))
    else:
        th = X[:, 1]
        ddx, ddth = acc_fd[:, 0], acc_fd[:, 1]
        res = ddth + (np.cos(th) * ddx + G * np.sin(th)) / l
        scale = max(1.0, float(np.max(np.abs(acc_fd))))
        _residual(viol, details, "underactuation_residual", res[:, None], scale)
        # the force the cart equation implies must respect the bound too (FD accuracy: relative tol)
        u_impl = (M + m) * ddx + m * l * np.cos(th) * ddth - m * l * np.sin(th) * X[:, 3] ** 2
        details["max_force"] = float(np.max(np.abs(u_impl)))
        viol["force_bound"] = max(0.0, details["max_force"] - const["force_max"] * (1 + tol.ode_residual_rms) - tol.force_bound)

    theta0 = float(tau["initial_angle"])
    viol["initial_state"] = float(np.max(np.abs(X[0] - np.array([0.0, theta0, 0.0, 0.0]))))
    th_end = X[-1, 1]
    viol["final_state"] = float(max(abs(abs(th_end) - math.pi), abs(X[-1, 0]), abs(X[-1, 2]), abs(X[-1, 3])))
    viol["track_bound"] = max(0.0, float(np.max(np.abs(X[:, 0]))) - const["track_half_length"])
    T_min, T_max = tau.get("T_min"), tau.get("T_max")
    lo = -math.inf if T_min is None else float(T_min)
    hi = math.inf if T_max is None else float(T_max)
    viol["duration"] = max(0.0, lo - T, T - hi)
    details["final_theta"] = float(th_end)
    limits = {k: getattr(tol, k) for k in viol}
    return ValidationReport.from_checks(viol, limits, details)


class SwingupValidator(Validator):
    """The swing-up's validator for the pipeline (problem constants come from the run's config)."""

    tolerances_cls = SwingupTolerances
    # Dynamically feasible: the pole equation holds on average (the cart force it implies is then
    # realisable), the implied force and the cart stay within their bounds, the duration is allowed;
    # the start and end states within 0.02 (m, rad, m/s, rad/s) instead of the strict 1e-4 / 1e-3.
    levels = {"dynamic": (("underactuation_residual_rms", "force_bound", "track_bound", "duration",
                           "initial_state", "final_state"), {"initial_state": 0.02, "final_state": 0.02})}

    def check(self, tau, X, T, U=None, extras=None, *, tol, problem_config=None) -> ValidationReport:
        return validate_swingup_trajectory(tau, X, T, U, constants=problem_config, tol=tol)


VALIDATOR = SwingupValidator()
