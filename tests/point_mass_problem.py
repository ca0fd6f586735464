"""A test-only problem: a point mass moved from rest to rest, to show that one file and one
registration give a problem the whole pipeline (solve, shards, validation, training, evaluation).

State [x, v], control u (force), dynamics x'' = u / mass; trapezoidal collocation on `knots`
intervals; free duration T in [T_min, T_max]; cost integral of u^2 dt. The task is the distance to
travel, the mass and T_max. Imported (which registers it) by tests/conftest.py.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gtl_pipeline.checks import check_int
from gtl_pipeline.problems.base import Problem, TaskParameter, TaskSpace, Transcription, merge_options
from gtl_pipeline.problems.bundle import ErrorMetric, ProblemBundle
from gtl_pipeline.problems.registry import register
from gtl_pipeline.validation import Tolerances, ValidationReport, Validator

TASKS = {
    "distance": TaskParameter("distance", 0.2, 2.0, "m", "distance from rest to rest"),
    "mass": TaskParameter("mass", 0.5, 2.0, "kg", "moved mass"),
    "T_max": TaskParameter("T_max", 1.0, 3.0, "s", "latest arrival"),
}
OPTIONS = {"name": "point_mass", "knots": 10, "L_T": 16, "task_space": None, "u_max": 20.0, "T_min": 0.5}


class PointMassProblem(Problem):
    name = "point_mass"

    def __init__(self, config: dict | None = None):
        self.opts = merge_options(self.name, OPTIONS, config)
        self.N = check_int("problem.knots", self.opts["knots"], 2, 100)
        self.L_T = check_int("problem.L_T", self.opts["L_T"], 8, 1000)
        self.task_space = TaskSpace.from_config(TASKS, self.opts["task_space"], "problem.task_space")
        self.state_names, self.control_names = ["x", "v"], ["u"]
        self.channel_scales, self.T_scale, self.cost_scale = np.array([0.5, 1.0]), 0.2, 1.0

    def transcribe(self) -> Transcription:
        import casadi as ca

        N = self.N
        w = ca.SX.sym("w", 3 * (N + 1) + 1)
        tau = ca.SX.sym("tau", self.task_space.m)
        X, U, T = ca.reshape(w[: 2 * (N + 1)], 2, N + 1), w[2 * (N + 1): 3 * (N + 1)], w[-1]
        h, mass = T / N, tau[1]
        g, J = [], 0
        for k in range(N):
            f0, f1 = ca.vertcat(X[1, k], U[k] / mass), ca.vertcat(X[1, k + 1], U[k + 1] / mass)
            g.append(X[:, k + 1] - X[:, k] - h / 2 * (f0 + f1))
            J += h / 2 * (U[k] ** 2 + U[k + 1] ** 2)
        g.append(X[:, N] - ca.vertcat(tau[0], 0))
        s = np.linspace(0, N, self.L_T)
        k = np.minimum(np.floor(s).astype(int), N - 1)
        a = s - k
        # v linear between knots, x its exact integral (what the trapezoidal scheme enforces)
        rows = [ca.horzcat(X[0, ki] + h * (ai * X[1, ki] + ai**2 / 2 * (X[1, ki + 1] - X[1, ki])),
                           (1 - ai) * X[1, ki] + ai * X[1, ki + 1]) for ki, ai in zip(k, a)]
        urows = [(1 - ai) * U[ki] + ai * U[ki + 1] for ki, ai in zip(k, a)]

        def bounds(tau_num):
            n_w, u_max = 3 * (N + 1) + 1, self.opts["u_max"]
            lbw, ubw = np.full(n_w, -np.inf), np.full(n_w, np.inf)
            lbw[2 * (N + 1): 3 * (N + 1)], ubw[2 * (N + 1): 3 * (N + 1)] = -u_max, u_max
            lbw[0:2] = ubw[0:2] = 0.0
            lbw[-1], ubw[-1] = self.opts["T_min"], float(tau_num[2])
            zeros = np.zeros(2 * N + 2)
            return lbw, ubw, zeros, zeros

        return Transcription(w=w, g=ca.vertcat(*g), J=J, tau=tau, X_samples=ca.vertcat(*rows), T=T,
                             U_samples=ca.vertcat(*urows), bounds=bounds)

    def initial_guess(self, tau) -> np.ndarray:
        d, _, T = np.asarray(tau, float)
        s = np.linspace(0, 1, self.N + 1)
        return np.concatenate([np.ravel(np.stack([d * s, np.full_like(s, d / T)]), order="F"),
                               np.zeros(self.N + 1), [T]])

    def guess_from_trajectory(self, tau, X, T) -> np.ndarray:
        s, sk = np.linspace(0, 1, len(X)), np.linspace(0, 1, self.N + 1)
        xk = np.stack([np.interp(sk, s, X[:, i]) for i in range(2)])
        T = float(np.clip(T, self.opts["T_min"], tau[2]))
        u = np.gradient(xk[1], sk * T) * tau[1]
        return np.concatenate([np.ravel(xk, order="F"), u, [T]])


@dataclass(frozen=True)
class PointMassTolerances(Tolerances):
    kind = "point_mass"
    kinematics: float = 0.05  # |dx/dt - v| relative to max |v|
    boundary: float = 1e-4    # rest at 0, rest at the distance


class PointMassValidator(Validator):
    tolerances_cls = PointMassTolerances

    def check(self, tau, X, T, U=None, extras=None, *, tol, problem_config=None) -> ValidationReport:
        X, T = np.asarray(X, float), float(T)
        if not np.all(np.isfinite(X)) or not math.isfinite(T) or T <= 0:
            return ValidationReport.from_checks({"finite": math.inf}, {"finite": 0.0})
        dx = np.gradient(X[:, 0], np.linspace(0, T, len(X)))
        viol = {"kinematics": float(np.max(np.abs(dx - X[:, 1])) / max(1.0, np.max(np.abs(X[:, 1])))),
                "boundary": float(max(abs(X[0, 0]), abs(X[0, 1]), abs(X[-1, 0] - tau["distance"]), abs(X[-1, 1])))}
        return ValidationReport.from_checks(viol, {k: getattr(tol, k) for k in viol})


BUNDLE = register(ProblemBundle(
    name="point_mass", problem="tests.point_mass_problem:PointMassProblem",
    validator=PointMassValidator(), metric=ErrorMetric(unit="m", channels=("x",)),
    smoke_options={"knots": 6},
))
