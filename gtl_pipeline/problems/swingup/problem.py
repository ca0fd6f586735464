"""Cart-pole swing-up: a problem that solves in tens of milliseconds, with a discontinuous optimal map.

The pole starts at rest near hanging (theta = 0, angle theta0) and must end upright at rest with the
cart back at the centre. "Upright" is theta_T^2 = pi^2: both +pi and -pi are allowed, so the swing
direction is the optimiser's choice; it flips at theta0 = 0 where both directions cost the same.
That switching surface is what plain regression averages over and GTL learns to avoid.

Transcription: Hermite-Simpson (separated form) on `intervals` intervals, free final time T within
the task's bounds. The L_T samples of X are the cubic Hermite interpolant of the scheme (the same
polynomial the collocation constraints enforce), controls are the scheme's quadratic.
"""
from __future__ import annotations

import math

import numpy as np

from gtl_pipeline.checks import check, check_float, check_int, check_mapping
from gtl_pipeline.problems.base import Problem, TaskParameter, TaskSpace, Transcription, merge_options

G = 9.81  # m/s^2, shared with the validator next to this file

# The ranges a config may choose from ...
SUPPORTED_TASK_SPACE = {
    "pole_mass": TaskParameter("pole_mass", 0.05, 2.0, "kg", "mass at the tip of the pole"),
    "pole_length": TaskParameter("pole_length", 0.2, 2.0, "m", "pole length"),
    "T_min": TaskParameter("T_min", 0.5, 4.0, "s", "lower bound of the duration"),
    "T_max": TaskParameter("T_max", 0.5, 6.0, "s", "upper bound of the duration"),
    "initial_angle": TaskParameter("initial_angle", -1.5, 1.5, "rad", "initial pole angle (0 = hanging)"),
}
# ... and the ones used where it says nothing: one pump-count regime, one switching surface (theta0 = 0).
DEFAULT_RANGES = {"pole_mass": [0.2, 0.4], "pole_length": [0.5, 0.6], "T_min": [1.4, 1.7], "T_max": [1.8, 2.0],
                  "initial_angle": [-0.5, 0.5]}

OPTIONS = {
    "name": "swingup", "intervals": 50, "L_T": 200, "task_space": None, "cart_mass": 1.0,
    "force_max": 20.0, "track_half_length": 1.5,
    # Per-channel scales of the guided penalty (x, theta, x_dot, theta_dot), T scale, nominal cost J0.
    "channel_scales": [0.5, 1.0, 1.5, 4.0], "T_scale": 0.2, "cost_scale": 60.0,
}


def cartpole_dynamics(x, u, m_pole, length, m_cart, sin=np.sin, cos=np.cos):
    """Point-mass pole on a cart (theta = 0 hanging down): numpy by default, CasADi with its sin/cos."""
    _, th, dx, dth = x[0], x[1], x[2], x[3]
    s, c = sin(th), cos(th)
    den = m_cart + m_pole * s**2
    ddx = (length * m_pole * s * dth**2 + u + m_pole * G * c * s) / den
    ddth = -(length * m_pole * c * s * dth**2 + u * c + (m_cart + m_pole) * G * s) / (length * den)
    return [dx, dth, ddx, ddth]


class SwingUpProblem(Problem):
    name = "swingup"

    def __init__(self, config: dict | None = None):
        opts = merge_options(self.name, OPTIONS, config)
        check_int("problem.intervals", opts["intervals"], 4, 500)
        check_int("problem.L_T", opts["L_T"], 8, 2000)
        for key in ("cart_mass", "force_max", "track_half_length", "T_scale", "cost_scale"):
            check_float(f"problem.{key}", opts[key], 0.0, 1e9, low_open=True)
        cs = opts["channel_scales"]
        check(isinstance(cs, (list, tuple)) and len(cs) == 4, "problem.channel_scales", "must be 4 positive numbers")
        for i, v in enumerate(cs):
            check_float(f"problem.channel_scales[{i}]", v, 0.0, 1e9, low_open=True)
        ranges = check_mapping("problem.task_space", opts["task_space"])  # None: the default ranges
        self.task_space = TaskSpace.from_config(SUPPORTED_TASK_SPACE, {**DEFAULT_RANGES, **ranges}, "problem.task_space")
        lo = dict(zip(self.task_space.names, self.task_space.low))
        hi = dict(zip(self.task_space.names, self.task_space.high))
        check(hi["T_min"] <= lo["T_max"], "problem.task_space.T_min",
              "every sampled T_min must be <= every sampled T_max (ranges overlap)")
        self.opts = opts
        self.N = opts["intervals"]
        self.L_T = opts["L_T"]
        self.state_names = ["cart_x", "pole_theta", "cart_x_vel", "pole_theta_vel"]
        self.control_names = ["cart_force"]
        self.channel_scales = np.asarray(opts["channel_scales"], float)
        self.T_scale = float(opts["T_scale"])
        self.cost_scale = float(opts["cost_scale"])

    # ---- layout of w: knots x (N+1, 4), mids x (N, 4), knot u (N+1), mid u (N), T ----
    def _split(self, w):
        import casadi as ca
        N = self.N
        i = 0
        xk = ca.reshape(w[i:i + 4 * (N + 1)], 4, N + 1); i += 4 * (N + 1)
        xm = ca.reshape(w[i:i + 4 * N], 4, N); i += 4 * N
        uk = w[i:i + N + 1]; i += N + 1
        um = w[i:i + N]; i += N
        return xk, xm, uk, um, w[i]

    def _pack(self, xk, xm, uk, um, T) -> np.ndarray:
        return np.concatenate([np.ravel(xk, order="F"), np.ravel(xm, order="F"), uk, um, [T]])

    @property
    def n_w(self) -> int:
        return 4 * (2 * self.N + 1) + 2 * self.N + 1 + 1

    def _sample_grid(self):
        """Interval index and local coordinate of each of the L_T uniform samples (fixed, T-independent)."""
        s = np.linspace(0.0, 1.0, self.L_T) * self.N
        k = np.minimum(np.floor(s).astype(int), self.N - 1)
        return k, s - k

    def transcribe(self) -> Transcription:
        import casadi as ca
        N = self.N
        w = ca.SX.sym("w", self.n_w)
        tau = ca.SX.sym("tau", self.task_space.m)
        names = self.task_space.names
        m_pole, length = tau[names.index("pole_mass")], tau[names.index("pole_length")]
        m_cart = self.opts["cart_mass"]
        xk, xm, uk, um, T = self._split(w)
        h = T / N

        def f(x, u):
            return ca.vertcat(*cartpole_dynamics(x, u, m_pole, length, m_cart, ca.sin, ca.cos))

        fk = [f(xk[:, k], uk[k]) for k in range(N + 1)]
        g, J = [], 0
        for k in range(N):
            fm = f(xm[:, k], um[k])
            g.append(xm[:, k] - (xk[:, k] + xk[:, k + 1]) / 2 - h / 8 * (fk[k] - fk[k + 1]))
            g.append(xk[:, k + 1] - xk[:, k] - h / 6 * (fk[k] + 4 * fm + fk[k + 1]))
            J += h / 6 * (uk[k] ** 2 + 4 * um[k] ** 2 + uk[k + 1] ** 2)
        g.append(xk[1, N] ** 2 - math.pi**2)  # upright, either way round
        g = ca.vertcat(*g)

        kk, sig = self._sample_grid()
        X_rows, U_rows = [], []
        for k, s in zip(kk, sig):
            h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
            X_rows.append((h00 * xk[:, k] + h10 * h * fk[k] + h01 * xk[:, k + 1] + h11 * h * fk[k + 1]).T)
            l0, lm, l1 = 2 * (s - 0.5) * (s - 1), -4 * s * (s - 1), 2 * s * (s - 0.5)
            U_rows.append(l0 * uk[k] + lm * um[k] + l1 * uk[k + 1])
        X_samples = ca.vertcat(*X_rows)
        U_samples = ca.vertcat(*U_rows)
        n_g = g.numel()

        def bounds(tau_num):
            t = self.task_space.as_dict(tau_num)
            inf = np.inf
            d, fmax = self.opts["track_half_length"], self.opts["force_max"]
            x_lo = np.tile([-d, -inf, -inf, -inf], 2 * N + 1)
            x_hi = np.tile([d, inf, inf, inf], 2 * N + 1)
            lbw = np.concatenate([x_lo, np.full(2 * N + 1, -fmax), [t["T_min"]]])
            ubw = np.concatenate([x_hi, np.full(2 * N + 1, fmax), [t["T_max"]]])
            # initial state at rest at the task's angle, final cart at the centre at rest
            lbw[0:4] = ubw[0:4] = [0.0, t["initial_angle"], 0.0, 0.0]
            for i in (0, 2, 3):
                lbw[4 * N + i] = ubw[4 * N + i] = 0.0
            zeros = np.zeros(n_g)
            return lbw, ubw, zeros, zeros

        return Transcription(w=w, g=g, J=J, tau=tau, X_samples=X_samples, T=T, U_samples=U_samples,
                             bounds=bounds)

    # ---- guesses ----
    def initial_guess(self, tau) -> np.ndarray:
        """Angle on a line from theta0 to +-pi (towards the side the pole already leans): converges reliably."""
        t = self.task_space.as_dict(tau)
        th0 = t["initial_angle"]
        target = math.pi if th0 >= 0 else -math.pi
        T = 0.5 * (t["T_min"] + t["T_max"])
        s_k = np.linspace(0, 1, self.N + 1)
        s_m = (s_k[:-1] + s_k[1:]) / 2

        def states(s):
            th = th0 + (target - th0) * s
            return np.stack([np.zeros_like(s), th, np.zeros_like(s), np.full_like(s, (target - th0) / T)])

        return self._pack(states(s_k), states(s_m), np.zeros(self.N + 1), np.zeros(self.N), T)

    def guess_from_trajectory(self, tau, X, T) -> np.ndarray:
        """Resample an L_T-sample trajectory (e.g. a network prediction) on the collocation grid.

        Forces follow from the cart equation with x_ddot from differentiating x_dot, so the guess is
        nearly dynamically consistent and Ipopt starts close to Z.
        """
        t = self.task_space.as_dict(tau)
        T = float(np.clip(T, t["T_min"], t["T_max"]))
        X = np.asarray(X, float)
        s = np.linspace(0, 1, X.shape[0])
        s_k = np.linspace(0, 1, self.N + 1)
        s_m = (s_k[:-1] + s_k[1:]) / 2
        interp = lambda q: np.stack([np.interp(q, s, X[:, i]) for i in range(4)])  # noqa: E731
        xk, xm = interp(s_k), interp(s_m)
        xk[:, 0] = [0.0, t["initial_angle"], 0.0, 0.0]
        ddx = np.gradient(X[:, 2], s * T)
        th, dth = X[:, 1], X[:, 3]
        m, L, mc = t["pole_mass"], t["pole_length"], self.opts["cart_mass"]
        u = (mc + m * np.sin(th) ** 2) * ddx - L * m * np.sin(th) * dth**2 - m * G * np.cos(th) * np.sin(th)
        fmax = self.opts["force_max"]
        u = np.clip(u, -fmax, fmax)
        return self._pack(xk, xm, np.interp(s_k, s, u), np.interp(s_m, s, u), T)

    # Adaptive mu: 200/200 sampled tasks converged (monotone: 197, three cycling to max_iter),
    # median 18 iterations instead of 25 (measured on this 2-core box).
    solver_defaults = {"ipopt": {"max_iter": 500, "tol": 1e-8, "acceptable_tol": 1e-5, "acceptable_iter": 10,
                                 "mu_strategy": "adaptive"}}
