"""Periodic flat-foot walking of Talos' legs (12 joints): one problem class, two variants.

One single-support step: the LEFT foot is flat and fixed (world frame = left sole frame, on the
ground plane), the right foot lifts from (-step_length, -step_width, -step_height), clears the
ground and lands flat at (+step_length, -step_width, +step_height) with a plastic 6D impact.  The
post-impact state, mirrored left/right, is the initial state (periodic gait; on stairs the whole
robot climbs by step_height per step, which the mirror map does not see).

Variants (option ``variant``; every option can still be overridden, see ``VARIANTS``):

* ``energy`` (default, ``configs/talos_walk.yaml``): 16 task parameters (patient height and weight,
  thigh and shank lengths, 12 gait features), energy cost = Joule losses of the motors
  (``effort_coefficient`` * integral ||u||^2 dt) + the kinetic energy lost at the impact
  (1/2 dv^T M dv = -1/2 v_sole^- . Lambda), tiny regularisers; inscribed friction pyramid, yaw
  torque limit, CoP margin, minimum normal force, the same for the impact impulse; swing-foot path
  constraints at the knots AND at the midpoints of the intervals.
* ``smooth`` (``configs/talos_walk_smooth.yaml``): the earlier 8-parameter problem (step length /
  width, clearance, T_min, T_max, thigh / shank scale, payload), torque^2 + posture regulariser.

Transcription (``transcription.py``, as knot / interval / impact blocks that can be compiled):
collocation on ``knots`` intervals (N) with the ``scheme`` of problems/schemes.py (linear
acceleration for the energy variant, trapezoidal for smooth).  Inverse-dynamics form: per
knot the joint positions q, velocities v and accelerations a (12 each), the base twist and spatial
acceleration (6 + 6) and the stance wrench (6); the base pose is the inverse of the left-leg
forward kinematics, the joint torques are the joint rows of the RNEA (explicit).  Impact:
post-impact velocity v+ (18) and impulse Lambda (6).  All task parameters are NLP parameters or
tau-dependent bounds: the NLP is built once.  See docs/walking.md.

Samples: X at L_T uniform times, consistent with the scheme (velocities piecewise linear, positions
their exact integral); U, the stance wrench, base_q / base_v are the whole-body inverse dynamics /
stance-leg kinematics of the interpolant; ``cost_terms`` are the cumulative cost terms (their last
row is the split of J).
"""
from __future__ import annotations

import math

import numpy as np

from gtl_pipeline.checks import check
from gtl_pipeline.problems.base import Problem, TaskParameter, TaskSpace, Transcription, merge_options
from gtl_pipeline.robots import talos
from gtl_pipeline.robots.mirror import JOINT_PERM, JOINT_SIGNS

from .ik import stance_ik
from .morphology import F_SCALE, NJ, morphology
from .points import interior_fractions
from .profile import WARPS, swing_profile

SQRT2 = math.sqrt(2.0)

TP = TaskParameter
GAIT16_TASK_SPACE = {
    # patient / exoskeleton morphology
    "height": TP("height", 1.50, 1.95, "m", "patient height: HAT and foot geometry (Winter's tables)"),
    "weight": TP("weight", 45.0, 100.0, "kg", "patient weight: HAT 0.678 W, thigh / shank / foot 0.100 / 0.0465 / 0.0145 W"),
    "thigh_length": TP("thigh_length", 0.32, 0.44, "m", "hip-knee length of the (exoskeleton) leg"),
    "shank_length": TP("shank_length", 0.27, 0.38, "m", "knee-ankle length"),
    # gait features
    "step_length": TP("step_length", 0.04, 0.24, "m", "swing sole from x = -step_length to +step_length"),
    "step_width": TP("step_width", 0.16, 0.26, "m", "lateral distance between the sole centres"),
    "duration": TP("duration", 0.45, 1.4, "s", "step duration T (single support)"),
    "clearance": TP("clearance", 0.01, 0.10, "m", "swing sole height above the terrain line at the apex"),
    "step_height": TP("step_height", -0.05, 0.12, "m", "stairs: landing sole at z = +h (ground normal)"),
    "apex_timing": TP("apex_timing", 0.3, 0.7, "", "fraction of the step at which the clearance profile peaks"),
    "ground_slope": TP("ground_slope", -0.15, 0.15, "rad", "ground inclination (uphill > 0) about the lateral axis"),
    "pelvis_height": TP("pelvis_height", 0.85, 0.985, "", "mean pelvis height / straight-leg pelvis height"),
    "trunk_pitch": TP("trunk_pitch", -0.1, 0.2, "rad", "mean forward lean of the pelvis/trunk from the vertical"),
    "pelvis_sway": TP("pelvis_sway", 0.0, 0.5, "", "mean lateral pelvis shift towards the swing side / step_width"),
    "pelvic_rotation": TP("pelvic_rotation", -0.1, 0.2, "rad", "pelvis yaw at touchdown (the swing hip forward > 0)"),
    "touchdown_speed": TP("touchdown_speed", 0.0, 0.3, "m/s", "landing softness: the largest sole speed along the ground normal at touchdown"),
}
# Sampled by default: every declared range in full (issue 16; tasks where the step cannot be
# done are recorded as 'infeasible', not sampled around).
GAIT16_RANGES = {n: [p.low, p.high] for n, p in GAIT16_TASK_SPACE.items()}
LEGACY8_TASK_SPACE = {
    "step_length": TP("step_length", 0.05, 0.20, "m",
                      "half stride: the swing sole goes from x = -step_length to +step_length"),
    "step_width": TP("step_width", 0.16, 0.24, "m", "lateral distance between the sole centres"),
    "clearance": TP("clearance", 0.02, 0.08, "m", "minimum swing sole height at mid-step"),
    "T_min": TP("T_min", 0.5, 0.9, "s", "lower bound of the step duration"),
    "T_max": TP("T_max", 0.7, 1.3, "s", "upper bound of the step duration"),
    "thigh_scale": TP("thigh_scale", 0.85, 1.15, "", "scale of the thigh (hip-knee) length"),
    "shank_scale": TP("shank_scale", 0.85, 1.15, "", "scale of the shank (knee-ankle) length"),
    "payload_mass": TP("payload_mass", 0.0, 20.0, "kg", "point mass on the pelvis at robots.talos.PAYLOAD_OFFSET"),
}
LEGACY8_RANGES = {
    "step_length": [0.06, 0.16], "step_width": [0.17, 0.22], "clearance": [0.03, 0.07],
    "T_min": [0.6, 0.7], "T_max": [0.9, 1.1], "thigh_scale": [0.9, 1.1], "shank_scale": [0.9, 1.1],
    "payload_mass": [0.0, 10.0],
}
TASK_SETS = {"gait16": (GAIT16_TASK_SPACE, GAIT16_RANGES), "legacy8": (LEGACY8_TASK_SPACE, LEGACY8_RANGES)}

OPTIONS = {
    "name": "talos_walk",
    "variant": "energy",         # preset of the options below (VARIANTS); explicit keys override it
    "knots": 20,                 # number of collocation intervals N (N + 1 knot points)
    "scheme": None,              # 'linear_acceleration' (a linear between knots: v quadratic, q cubic, exact)
                                 # | 'trapezoidal' (v linear between knots, q its integral, a_k at knots only)
    "L_T": 200,
    "tasks": None,               # 'gait16' | 'legacy8'
    "task_space": None,          # ranges {name: [low, high]} within the supported ones
    "cost": None,                # 'energy' (Joule losses + impact loss) | 'smooth' (torque^2 + posture)
    "effort_coefficient": None,  # W / (N m)^2: Joule losses = effort_coefficient * integral ||u||^2 dt
    "impact_weight": None,       # weight of the impact loss 1/2 dv^T M dv (J) in J
    "min_normal_force": 50.0,    # N, stance normal force lower bound
    "friction_mu": 0.6,          # friction coefficient (stance wrench and impact impulse)
    "friction_model": None,      # 'inscribed' (|f_x|, |f_y| <= mu f_z / sqrt 2) | 'pyramid' (<= mu f_z)
    "yaw_torque_mu": None,       # m: |t_z| <= yaw_torque_mu * f_z (None: no limit)
    "cop_margin": 0.02,          # m, CoP stays this far inside the sole rectangle
    "min_impulse": None,         # N s, lower bound of the normal impact impulse
    "impulse_cop": None,         # bool: impulse CoP inside the sole (margin) and yaw limit
    "knee_min": 0.2,             # rad, stance knee lower bound (no straight-knee singularity)
    "max_pelvis_tilt": 0.3,      # rad, angle between the pelvis z axis and the vertical (gravity)
    "max_pelvis_yaw": 0.3,       # rad (as |sin| of the heading)
    "max_pelvis_roll": None,     # rad, lateral lean: |asin| of the pelvis z axis's lateral component (None: the
                                 # tilt bound alone; at low pelvis_sway the optimum leans sideways to it, docs/simulation.md)
    "foot_separation": 0.14,     # m, swing sole centre stays at y <= -foot_separation (no foot collision)
    "max_landing_speed": None,   # m/s per axis, swing sole linear velocity just before impact
    "max_landing_angular_speed": None,  # rad/s per axis, swing sole angular velocity before impact
    "interior_points": None,     # bool: swing-foot path constraints also at the interval midpoints, or a list
                                 # of fractions of the interval in (0, 1) where they hold ([0.25, 0.5, 0.75])
    "interior_wrench": None,     # bool | fractions: stance wrench constraints also between the knots
    "interior_torque": None,     # bool | fractions: joint torque limits also between the knots (the whole-body
                                 # inverse dynamics of the interpolant, as the validator computes it)
    "limit_margin": 0.97,        # fraction of the URDF velocity / torque limits used in the NLP
    "position_limit_margin": None,  # rad, the NLP's joint range is the URDF one shrunk by this at both ends
    "apex_warp": "power",        # the clearance profile's time warp (profile.swing_profile): 'power' (the earlier
                                 # definition, steep at lift-off for apex_timing < 1/2) | 'rational' (O(s^2) at both ends)
    "corner_margin": 0.0,        # m, the swing sole's corners at least this far above the terrain line at the
                                 # interior knots (and midpoints), faded out over the last 10% of the step
                                 # (profile.corner_margin_profile): room for the tracking error of an executed swing
    "posture_weight": None,      # posture regulariser towards half-sitting (units of effort * torque_ref^2)
    "torque_ref": 100.0,         # N m, scale converting the posture term to torque^2 units
    "motor_constants": None,     # 'effort_limit': per-joint K_j proportional to the URDF effort limit
                                 # (talos.motor_constants; effort_coefficient is 1/K^2 at 160 N m) | 'uniform'
    "touchdown": None,           # 'bound': the landing sole's normal speed <= touchdown_speed (the impact
                                 # loss decides the landing) | 'equality': = touchdown_speed
    "accel_weight": None,        # joint acceleration regulariser (same units)
    "jerk_weight": None,         # regulariser on the knot-to-knot acceleration changes (same units, s^2):
                                 # removes the alternating a_k mode that the trapezoidal scheme leaves free
    "channel_scales": [0.2] * NJ + [1.5] * NJ,
    "T_scale": 0.1,
    "cost_scale": None,          # J0: nominal cost (measured median over the default task space)
    "store_cost_terms": True,    # extra 'cost_terms' [L_T, 6]: cumulative cost terms (COST_TERMS)
    "initial_guess": "half_sitting",  # cold start: 'half_sitting' | 'ik' (see initial_guess)
    "multistart": None,          # {k, x_tol, cost_tol}: k diverse starts of the ORIGINAL problem's solves,
                                 # the best-cost optimum kept (problems/multistart.py); None: one start
}

VARIANTS = {
    "energy": {"scheme": "linear_acceleration", "tasks": "gait16", "cost": "energy", "effort_coefficient": 0.01, "impact_weight": 1.0,
               "friction_model": "inscribed", "yaw_torque_mu": 0.02, "min_impulse": 0.0, "impulse_cop": True,
               "max_landing_speed": 1.0, "max_landing_angular_speed": 3.0, "interior_points": True,
               "interior_wrench": True, "interior_torque": True, "position_limit_margin": 0.005, "posture_weight": 1e-3, "accel_weight": 0.0, "jerk_weight": 2e-6,
               "cost_scale": 100.0, "motor_constants": "effort_limit", "touchdown": "bound"},
    "smooth": {"scheme": "trapezoidal", "tasks": "legacy8", "cost": "smooth", "effort_coefficient": 1.0, "impact_weight": 0.0,
               "friction_model": "pyramid", "yaw_torque_mu": None, "min_impulse": 0.0, "impulse_cop": False,
               "max_landing_speed": 0.3, "max_landing_angular_speed": 1.0, "interior_points": False,
               "interior_wrench": False, "interior_torque": False, "position_limit_margin": 0.0, "posture_weight": 0.1, "accel_weight": 1e-4, "jerk_weight": 0.0,
               "cost_scale": 1600.0, "motor_constants": "uniform", "touchdown": "equality"},
}
COST_TERMS = ["effort", "impact_loss", "posture_reg", "accel_reg", "jerk_reg", "total"]


def resolve_options(config: dict | None) -> dict:
    """The config's problem section over the variant's preset over OPTIONS (unknown keys are errors)."""
    config = dict(config or {})
    opts = merge_options("talos_walk", OPTIONS, config)
    check(opts["variant"] in VARIANTS, "problem.variant", f"must be one of {sorted(VARIANTS)}, got {opts['variant']!r}")
    for k, v in VARIANTS[opts["variant"]].items():
        if config.get(k) is None:
            opts[k] = v
    return opts


def _as_int(opts, key, lo, hi):
    v = opts[key]
    check(isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi, f"problem.{key}",
          f"must be an integer in [{lo}, {hi}], got {v!r}")
    return v


def _positive(opts, key, allow_zero=False, allow_none=False):
    v = opts[key]
    if v is None and allow_none:
        return
    try:
        x = float(v)
        ok = math.isfinite(x) and (x >= 0 if allow_zero else x > 0) and not isinstance(v, bool)
    except (TypeError, ValueError):
        ok = False
    check(ok, f"problem.{key}", f"must be a {'number >= 0' if allow_zero else 'positive number'}, got {v!r}")


class TalosWalkProblem(Problem):
    name = "talos_walk"

    def __init__(self, config: dict | None = None):
        opts = resolve_options(config)
        check(opts["name"] == self.name, "problem.name", f"expected {self.name!r}")
        self.N = _as_int(opts, "knots", 4, 200)
        self.L_T = _as_int(opts, "L_T", 8, 4000)
        check(opts["tasks"] in TASK_SETS, "problem.tasks", f"must be one of {sorted(TASK_SETS)}")
        check(opts["cost"] in ("energy", "smooth"), "problem.cost", "must be 'energy' or 'smooth'")
        check(opts["scheme"] in ("linear_acceleration", "trapezoidal"), "problem.scheme",
              "must be 'linear_acceleration' or 'trapezoidal'")
        check(opts["friction_model"] in ("inscribed", "pyramid"), "problem.friction_model",
              "must be 'inscribed' or 'pyramid'")
        for key in ("min_normal_force", "friction_mu", "knee_min", "max_pelvis_tilt", "max_pelvis_yaw",
                    "foot_separation", "max_landing_speed", "max_landing_angular_speed", "torque_ref",
                    "T_scale", "cost_scale", "effort_coefficient"):
            _positive(opts, key)
        for key in ("posture_weight", "accel_weight", "jerk_weight", "cop_margin", "impact_weight", "min_impulse",
                    "position_limit_margin", "corner_margin"):
            _positive(opts, key, allow_zero=True)
        _positive(opts, "yaw_torque_mu", allow_none=True)
        _positive(opts, "max_pelvis_roll", allow_none=True)
        for key in ("impulse_cop", "store_cost_terms"):
            check(isinstance(opts[key], bool), f"problem.{key}", "must be true or false")
        for key in ("interior_points", "interior_wrench", "interior_torque"):
            interior_fractions(opts[key], f"problem.{key}")
        check(opts["cop_margin"] < min(talos.SOLE_HALF_LENGTH, talos.SOLE_HALF_WIDTH), "problem.cop_margin",
              "must be smaller than the sole half-width")
        check(0 < float(opts["limit_margin"]) <= 1, "problem.limit_margin", "must be in (0, 1]")
        cs = opts["channel_scales"]
        check(isinstance(cs, (list, tuple)) and len(cs) == 2 * NJ and all(float(s) > 0 for s in cs),
              "problem.channel_scales", f"must be {2 * NJ} positive numbers")
        check(opts["initial_guess"] in ("half_sitting", "ik"), "problem.initial_guess", "must be 'half_sitting' or 'ik'")
        check(opts["motor_constants"] in ("effort_limit", "uniform"), "problem.motor_constants",
              "must be 'effort_limit' or 'uniform'")
        check(opts["touchdown"] in ("bound", "equality"), "problem.touchdown", "must be 'bound' or 'equality'")
        check(opts["apex_warp"] in WARPS, "problem.apex_warp", f"must be one of {', '.join(WARPS)}")
        from gtl_pipeline.problems.multistart import parse as parse_multistart
        parse_multistart(opts["multistart"])  # checked with the config
        supported, default_ranges = TASK_SETS[opts["tasks"]]
        ranges = dict(default_ranges)
        if opts["task_space"] is not None:
            check(isinstance(opts["task_space"], dict), "problem.task_space", "must be a mapping name -> [low, high]")
            ranges.update(opts["task_space"])
        self.task_space = TaskSpace.from_config(supported, ranges, "problem.task_space")
        lo = dict(zip(self.task_space.names, self.task_space.low))
        hi = dict(zip(self.task_space.names, self.task_space.high))
        if opts["tasks"] == "legacy8":
            check(hi["T_min"] <= lo["T_max"], "problem.task_space.T_min",
                  "every sampled T_min must be <= every sampled T_max (ranges overlap)")
        check(2 * talos.SOLE_HALF_WIDTH < lo["step_width"] and float(opts["foot_separation"]) < lo["step_width"],
              "problem.task_space.step_width", "must exceed the foot width and foot_separation")
        self.opts = opts
        self.gait16 = opts["tasks"] == "gait16"
        self.state_names = list(talos.LEG_JOINT_NAMES) + [f"{n}_vel" for n in talos.LEG_JOINT_NAMES]
        self.control_names = [f"{n}_torque" for n in talos.LEG_JOINT_NAMES]
        self.channel_scales = np.asarray(cs, float)
        self.T_scale = float(opts["T_scale"])
        self.cost_scale = float(opts["cost_scale"])
        self.extra_names = {
            "base_q": ["base_x", "base_y", "base_z", "base_qx", "base_qy", "base_qz", "base_qw"],
            "base_v": ["base_vx", "base_vy", "base_vz", "base_wx", "base_wy", "base_wz"],
            "stance_wrench": ["fx", "fy", "fz", "tx", "ty", "tz"],
        }
        if opts["store_cost_terms"]:
            self.extra_names["cost_terms"] = list(COST_TERMS)
        # the cost split of every trajectory as plain shard columns (scalar_cost_<term>; `gtl inspect` shows it)
        self.scalar_names = [f"cost_{t}" for t in COST_TERMS]
        self._sym = None

    def __getstate__(self):
        d = dict(self.__dict__)
        d["_sym"] = None
        d["_ik_cache"] = None
        d["_lift_fn"] = None
        d["_fns"] = None
        return d

    # ------------------------------------------------------------------ task -> model quantities
    def task_quantities(self, tau) -> dict:
        """Model quantities of a task (CasADi symbols or floats): morphology vector, geometry, gravity."""
        import casadi as ca
        tn = {n: tau[i] for i, n in enumerate(self.task_space.names)}
        g0 = talos.GRAVITY
        if self.gait16:
            ub = talos.upper_body_from_anthropometry(tn["height"], tn["weight"])
            st, ss = tn["thigh_length"] / talos.THIGH_LENGTH, tn["shank_length"] / talos.SHANK_LENGTH
            # the coupled patient-exoskeleton model (casadi_dynamics: the 11-entry morphology)
            morph = ca.vertcat(st, ss, 0.0, *ub, tn["height"], tn["weight"])
            al = tn["ground_slope"]
            q = {"morph": morph, "L": tn["step_length"], "W": tn["step_width"], "c": tn["clearance"],
                 "h": tn["step_height"], "apex": tn["apex_timing"], "slope": al,
                 "gravity": ca.vertcat(-g0 * ca.sin(al), 0.0, -g0 * ca.cos(al)),
                 "up": ca.vertcat(ca.sin(al), 0.0, ca.cos(al)), "fwd": ca.vertcat(ca.cos(al), 0.0, -ca.sin(al)),
                 "straight_height": -talos.HIP_OFFSET[2] + tn["thigh_length"] + tn["shank_length"] + talos.ANKLE_HEIGHT}
        else:
            morph = ca.vertcat(tn["thigh_scale"], tn["shank_scale"], tn["payload_mass"])
            q = {"morph": morph, "L": tn["step_length"], "W": tn["step_width"], "c": tn["clearance"], "h": 0.0,
                 "apex": 0.5, "slope": 0.0, "gravity": ca.DM([0.0, 0.0, -g0]), "up": ca.DM([0, 0, 1.0]),
                 "fwd": ca.DM([1.0, 0, 0])}
        q["tn"] = tn
        return q

    def effort_weights(self) -> np.ndarray:
        """Per-joint factors w_j of the Joule losses effort_coefficient * sum_j (w_j u_j)^2: K_ref / K_j
        (option motor_constants; ones when 'uniform')."""
        if self.opts["motor_constants"] == "uniform":
            return np.ones(NJ)
        return talos.MOTOR_CONSTANT_REF[0] / talos.motor_constants()

    def duration_bounds(self, t: dict) -> tuple[float, float]:
        return (t["duration"], t["duration"]) if self.gait16 else (t["T_min"], t["T_max"])

    def total_mass(self, t: dict) -> float:
        import casadi as ca
        tau = np.array([t[n] for n in self.task_space.names])
        return float(ca.DM(self.symbolic_model().total_mass(ca.DM(self.task_quantities(tau)["morph"]))))

    # ------------------------------------------------------------------ layout
    PER_KNOT = 3 * NJ + 18  # q, v, a, vb, ab, f

    @property
    def n_w(self) -> int:
        return (self.N + 1) * self.PER_KNOT + 1 + 18 + 6

    def _split(self, w):
        import casadi as ca
        N, P = self.N, self.PER_KNOT
        K = ca.reshape(w[: (N + 1) * P], P, N + 1)
        i = (N + 1) * P
        return {
            "q": K[0:12, :], "v": K[12:24, :], "a": K[24:36, :], "vb": K[36:42, :], "ab": K[42:48, :],
            "f": K[48:54, :], "T": w[i], "vplus": w[i + 1: i + 19], "lam": w[i + 19: i + 25],
        }

    def split_numeric(self, w) -> dict:
        import casadi as ca
        return {k: np.asarray(v) for k, v in self._split(ca.DM(np.asarray(w, float))).items()}

    def _pack(self, q, v, a, vb, ab, f, T, vplus, lam) -> np.ndarray:
        K = np.vstack([q, v, a, vb, ab, f])  # [54, N+1]
        return np.concatenate([K.ravel(order="F"), [T], vplus, lam])

    def symbolic_model(self):
        from gtl_pipeline.robots.casadi_dynamics import SymbolicModel
        if self._sym is None:
            self._sym = SymbolicModel()
        return self._sym

    def q_reference(self) -> np.ndarray:
        """Half-sitting posture, symmetrised under the mirror map (the SRDF ankle rolls are not)."""
        q = talos.half_sitting()
        return 0.5 * (q + q[JOINT_PERM] * JOINT_SIGNS)

    def _functions(self) -> dict:
        """Per-knot / impact / per-sample CasADi Functions (called on SX slices: fast graph building).

        Built once per process, and saved in the codegen cache ($GTL_CODEGEN_CACHE, problems/blocks.py)
        under a digest of what they are made from (the numeric model, the morphology size, the source of
        this module, casadi_dynamics and talos): a later process loads them (0.02 CPU s, not ~0.7)."""
        if self.__dict__.get("_fns") is None:
            from gtl_pipeline.problems.blocks import cached_functions

            self._fns = cached_functions("talos_walk", self._functions_key(), self._build_functions)
        return self._fns

    def _functions_key(self) -> bytes:
        import dataclasses
        import sys
        from pathlib import Path

        from gtl_pipeline.robots import casadi_dynamics

        from . import morphology as morph_mod
        sm = self.symbolic_model()
        parts = [b"talos_walk._functions 1", b"nm=%d" % (11 if self.gait16 else 3)]
        parts += [Path(m.__file__).read_bytes() for m in (sys.modules[__name__], morph_mod, casadi_dynamics, talos)]
        for j in sm._joints[1:]:
            parts += [np.ascontiguousarray(v).tobytes() if isinstance(v, np.ndarray) else repr(v).encode()
                      for v in (getattr(j, f.name) for f in dataclasses.fields(j))]
        for name in sorted(sm.frames):
            j, R, p = sm.frames[name]
            parts += [name.encode(), repr(j).encode(), np.ascontiguousarray(R).tobytes(), np.ascontiguousarray(p).tobytes()]
        parts += [repr((sm.names, sm.njoints, sm.nq, sm.nv, sm.gravity, sm.total_mass_default, sm.legs_mass,
                        sm._pelvis[0])).encode(), sm.payload_offset.tobytes(), np.ascontiguousarray(sm._pelvis[1]).tobytes(),
                  np.ascontiguousarray(sm._pelvis[2]).tobytes()]
        return b"\0".join(parts)

    def _build_functions(self) -> dict:
        import casadi as ca
        from gtl_pipeline.robots.casadi_dynamics import cross, mv, rot_to_quat, se3_act_motion, se3_actinv_force, se3_inv, se3_mul
        sm = self.symbolic_model()
        LF, RF = talos.LEFT_SOLE_FRAME, talos.RIGHT_SOLE_FRAME
        hl, hw = talos.SOLE_HALF_LENGTH, talos.SOLE_HALF_WIDTH
        corners = [ca.DM([sx * hl, sy * hw, 0.0]) for sx in (-1, 1) for sy in (-1, 1)]
        nm = 11 if self.gait16 else 3
        q, v, a = ca.SX.sym("q", NJ), ca.SX.sym("v", NJ), ca.SX.sym("a", NJ)
        vb, ab, f, morph = ca.SX.sym("vb", 6), ca.SX.sym("ab", 6), ca.SX.sym("f", 6), ca.SX.sym("morph", nm)
        grav = ca.SX.sym("grav", 3)
        bMl = sm.relative_placement(q, LF, morph)
        oMb = se3_inv(bMl)  # the left sole at the origin
        vfull, afull = ca.vertcat(vb, v), ca.vertcat(ab, a)
        fp = sm.forward_pass(q, vfull, afull, morph, base=oMb, gravity=grav)
        tau_all = sm.rnea(q, vfull, afull, morph, fext={LF: f}, base=oMb, fp=fp)
        vl, al = sm.frame_motion(fp, LF)
        al = al - ca.vertcat(-grav, ca.DM.zeros(3))  # the forward pass starts from a_0 = -gravity
        jR, jMr = sm.frame_of(RF)
        oMr = se3_mul(fp[0][jR], jMr)
        vr, _ = sm.frame_motion(fp, RF)
        cz = ca.vertcat(*[(oMr[1] + mv(oMr[0], c))[2] for c in corners])
        cvz = ca.vertcat(*[(mv(oMr[0], vr[0:3] + cross(vr[3:6], c)))[2] for c in corners])
        Rb = oMb[0]
        knot = ca.Function("knot", [q, v, a, vb, ab, f, morph, grav],
                           [tau_all[:6], vl, al, tau_all[6:], oMr[1], ca.vec(oMr[0]), cz, cvz, vr,
                            ca.vec(Rb), oMb[1]])
        # swing sole position and corner heights only (path constraints between knots)
        oMr_k = se3_mul(oMb, sm.relative_placement(q, RF, morph))
        swing = ca.Function("swing", [q, morph], [oMr_k[1], ca.vertcat(*[(oMr_k[1] + mv(oMr_k[0], c))[2] for c in corners]),
                                                  ca.vec(Rb)])
        vm, vp, lam = ca.SX.sym("vm", 18), ca.SX.sym("vp", 18), ca.SX.sym("lam", 6)
        fpi = sm.forward_pass(q, ca.DM.zeros(18), vp - vm, morph, base=oMb, gravity=False)
        res = sm.rnea(q, None, None, morph, fext={RF: lam}, base=oMb, fp=fpi)
        fpv = sm.forward_pass(q, vp, ca.DM.zeros(18), morph, base=oMb, gravity=False)
        impact = ca.Function("impact", [q, vm, vp, lam, morph], [res, sm.frame_motion(fpv, RF)[0]])
        # samples: whole-body inverse dynamics of the interpolated joint trajectory (q, v, a)
        ident = (ca.DM.eye(3), ca.DM.zeros(3))
        fpv = sm.forward_pass(q, ca.vertcat(ca.DM.zeros(6), v), ca.DM.zeros(18), morph, base=ident, gravity=False)
        bias, _ = sm.frame_motion(fpv, LF)
        vbs = se3_act_motion(bMl, (bias[0:3], bias[3:6]))
        vbs = -ca.vertcat(vbs[0], vbs[1])  # the stance sole does not move
        fp0 = sm.forward_pass(q, ca.vertcat(vbs, v), ca.vertcat(ca.DM.zeros(6), a), morph, base=oMb, gravity=False)
        _, drift = sm.frame_motion(fp0, LF)
        abs_ = se3_act_motion(bMl, (drift[0:3], drift[3:6]))
        abs_ = -ca.vertcat(abs_[0], abs_[1])  # ... nor accelerate
        vf, af = ca.vertcat(vbs, v), ca.vertcat(abs_, a)
        fp1 = sm.forward_pass(q, vf, af, morph, base=oMb, gravity=grav)
        tb = sm.rnea(q, vf, af, morph, base=oMb, fp=fp1)[:6]
        fs = se3_actinv_force(bMl, (tb[0:3], tb[3:6]))  # base rows = bMl.act(f)
        fs = ca.vertcat(fs[0], fs[1])
        us = sm.rnea(q, vf, af, morph, fext={LF: fs}, base=oMb, fp=fp1)[6:]
        sample = ca.Function("sample", [q, v, a, morph, grav],
                             [ca.vertcat(oMb[1], rot_to_quat(oMb[0])), vbs, us, fs])
        # the base motion and stance wrench implied by joint knots (the lift of a predicted trajectory)
        lift = ca.Function("lift", [q, v, a, morph, grav], [vbs, abs_, fs])
        return {"knot": knot, "impact": impact, "sample": sample, "swing": swing, "lift": lift}

    # ------------------------------------------------------------------ transcription
    def wrench_constraints(self, f, margin_min=None):
        """Linear inequalities (>= 0) of a stance wrench or an impulse (sole frame): friction, CoP, yaw."""
        import casadi as ca
        o = self.opts
        mu = float(o["friction_mu"]) / (SQRT2 if o["friction_model"] == "inscribed" else 1.0)
        hl, hw = talos.SOLE_HALF_LENGTH, talos.SOLE_HALF_WIDTH
        m = float(o["cop_margin"])
        fx, fy, fz, tx, ty, tz = (f[i] for i in range(6))
        rows = [mu * fz - fx, mu * fz + fx, mu * fz - fy, mu * fz + fy,
                (hw - m) * fz - tx, (hw - m) * fz + tx, (hl - m) * fz - ty, (hl - m) * fz + ty]
        if o["yaw_torque_mu"] is not None:
            ym = float(o["yaw_torque_mu"])
            rows += [ym * fz - tz, ym * fz + tz]
        return ca.vertcat(*rows)

    def transcribe(self) -> Transcription:
        """The NLP as blocks (talos_walk/transcription.py): inlined SX and compiled evaluations of one NLP."""
        from .transcription import transcribe

        return transcribe(self)

    def stage_form(self, tr):
        """The walking NLP in stage order (talos_walk/stages.py), for fatrop; None for legacy8 (T a variable)."""
        if not self.gait16:
            return None
        from .stages import stage_nlp

        return stage_nlp(self, tr)

    # ------------------------------------------------------------------ guesses
    def initial_guesses(self, tau) -> dict[str, np.ndarray]:
        """The diverse cold starts of the multi-start policy (problems/multistart.py): the configured
        cold guess first, then the other one ('half_sitting', 'ik'); an IK that fails is left out."""
        first = self.opts["initial_guess"]
        out = {first: self.initial_guess(tau)}
        other = "ik" if first == "half_sitting" else "half_sitting"
        g = self.initial_guess(tau, kind=other)
        if g is not None:
            out[other] = g
        return out

    def initial_guess(self, tau, kind: str | None = None) -> np.ndarray | None:
        """The cold start: option ``initial_guess`` 'half_sitting' (at rest at every knot) or 'ik'
        (inverse kinematics of a geometric step: the swing sole on the task's clearance profile, the
        pelvis level at the task's height, the COM moving from -L/2 to +L/2; velocities and
        accelerations by finite differences). Either way the stance foot carries the weight."""
        t = self.task_space.as_dict(tau)
        N = self.N
        q = np.tile(self.q_reference()[:, None], (1, N + 1))
        z = np.zeros((NJ, N + 1))
        v, a = z, z
        if (kind or self.opts["initial_guess"]) == "ik":
            qk = self._ik_guess(t)
            if qk is None and kind is not None:
                return None  # asked for explicitly (multi-start): no duplicate of the half-sitting guess
            if qk is not None:
                T = 0.5 * sum(self.duration_bounds(t))
                tk = np.linspace(0.0, T, N + 1)
                q = qk
                v = np.gradient(q, tk, axis=1, edge_order=2)
                a = np.gradient(v, tk, axis=1, edge_order=2)
        z6 = np.zeros((6, N + 1))
        f = z6.copy()
        m = self.total_mass(t)
        al = t.get("ground_slope", 0.0)
        f[0, :] = m * talos.GRAVITY * math.sin(al) / F_SCALE
        f[2, :] = m * talos.GRAVITY * math.cos(al) / F_SCALE
        T = 0.5 * sum(self.duration_bounds(t))
        return self._pack(q, v, a, z6, z6, f, T, np.zeros(18), np.zeros(6))

    def _ik_guess(self, t: dict):
        import pinocchio as pin

        from gtl_pipeline.robots.legs_model import ModelCache

        if getattr(self, "_ik_cache", None) is None:
            self._ik_cache = ModelCache(maxsize=4)
        wm = self._ik_cache.get(**morphology(t))
        L, W, h = t["step_length"], t["step_width"], t.get("step_height", 0.0)
        straight = -talos.HIP_OFFSET[2] + talos.THIGH_LENGTH * wm_scale(t, "thigh") + \
            talos.SHANK_LENGTH * wm_scale(t, "shank") + talos.ANKLE_HEIGHT
        base_z = t.get("pelvis_height", 0.93) * straight
        sway = t.get("pelvis_sway", 0.25)
        q = wm.full_q(np.array([0.0, 0.0, base_z, 0, 0, 0, 1]), self.q_reference())
        out = np.zeros((NJ, self.N + 1))
        periodic = getattr(self, "_ik_lateral", "periodic") == "periodic"
        for k, s in enumerate(np.linspace(0.0, 1.0, self.N + 1)):
            line, req = swing_profile(np.array(s), t["clearance"], h, t.get("apex_timing", 0.5), self.opts["apex_warp"])
            b = 3 * s ** 2 - 2 * s ** 3
            target = pin.SE3(np.eye(3), np.array([-L + 2 * L * b, -W, float(req) + 0.005 * (0 < s < 1)]))
            # lateral COM: mirror-periodic (y(0) = y(T) = -W/2, the mid-point of the two feet) with the
            # task's mean -sway W: -W/2 + W (1/2 - sway) (pi/2) sin(pi s); 'constant': -sway W throughout
            com_y = -W / 2 + W * (0.5 - sway) * 0.5 * math.pi * math.sin(math.pi * s) if periodic else -sway * W
            try:
                q = stance_ik(wm, q, target, base_z, np.array([-L / 2 + L * s, com_y]), iters=30, tol=1e-8)
            except (RuntimeError, np.linalg.LinAlgError):
                return None
            out[:, k] = q[wm.idx_q]
        lim = talos.joint_limits()
        if np.any(out < lim["q_min"][:, None] - 1e-9) or np.any(out > lim["q_max"][:, None] + 1e-9):
            out = np.clip(out, lim["q_min"][:, None] + 1e-3, lim["q_max"][:, None] - 1e-3)
        return out

    def guess_from_trajectory(self, tau, X, T) -> np.ndarray:
        """Resample an L_T-sample trajectory on the knots (accelerations by differentiation)."""
        t = self.task_space.as_dict(tau)
        T = float(np.clip(T, *self.duration_bounds(t)))
        X = np.asarray(X, float)
        s = np.linspace(0, 1, X.shape[0])
        sk = np.linspace(0, 1, self.N + 1)
        Xk = np.stack([np.interp(sk, s, X[:, i]) for i in range(X.shape[1])])
        q, v = Xk[:NJ], Xk[NJ:]
        A = np.gradient(X[:, NJ:], s * T, axis=0)  # on the samples, then at the knots: finer than knot differences
        a = np.stack([np.interp(sk, s, A[:, i]) for i in range(NJ)])
        vb, ab, f = self._lift(tau, q, v, a)
        vplus = np.concatenate([np.zeros(6), X[0, NJ:][JOINT_PERM] * JOINT_SIGNS])
        return self._pack(q, v, a, vb, ab, f / F_SCALE, T, vplus, np.zeros(6))

    def _lift(self, tau, q, v, a):
        """Base twist, base acceleration and stance wrench of joint knots [12, N+1] (the stance sole
        fixed): the primal lift of a trajectory given by its joints, instead of zeros and static weight."""
        import casadi as ca
        if getattr(self, "_lift_fn", None) is None:
            self._lift_fn = self._functions()["lift"].map(self.N + 1)
        tq = self.task_quantities(np.asarray(tau, float))
        vb, ab, f = self._lift_fn(q, v, a, ca.DM(tq["morph"]), ca.DM(tq["gravity"]))
        return np.asarray(vb), np.asarray(ab), np.asarray(f)

    # mumps_pivot_order 0 (AMD): 1.17x METIS (5) per compiled solve, same optimum (README); METIS was
    # 2-4x faster than the default (7) with the SX interpreter (solver-notes).
    solver_defaults = {"ipopt": {"max_iter": 500, "tol": 1e-6, "acceptable_tol": 1e-4, "acceptable_iter": 5,
                                 "mumps_pivot_order": 0, "linear_solver": "mumps"},
                       "fatrop": {"max_iter": 500, "tolerance": 1e-6, "tol_acceptable": 1e-4, "acceptable_iter": 5}}
    # Guided solves (and solves from a prediction) stop at 150 iterations: 91 guided solves from W^0's
    # predictions over the declared ranges converged in <= 111 (p99 65), while the 9 that failed ran
    # 500 + 500 (warm, then the cold fallback) and took 89% of the stage's CPU (README, issue 13).
    guided_max_iter = 150


def wm_scale(t: dict, seg: str) -> float:
    """Thigh / shank scale of a task of either task set."""
    if f"{seg}_length" in t:
        return t[f"{seg}_length"] / (talos.THIGH_LENGTH if seg == "thigh" else talos.SHANK_LENGTH)
    return t.get(f"{seg}_scale", 1.0)


def cost_split(cost_terms: np.ndarray) -> dict[str, float]:
    """Per-trajectory cost terms from the stored extra ``cost_terms`` [L_T, 6] (its last row)."""
    last = np.asarray(cost_terms, float)[-1]
    return dict(zip(COST_TERMS, (float(x) for x in last)))
