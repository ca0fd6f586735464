"""What a simulated walk says about a planner: fell or not, CoP excursions, tracking, speed.

- fell: the pelvis fell below `walk.FALL_HEIGHT` above the lower sole or tilted past `walk.FALL_TILT`.
- CoP: of the planned stance sole (MuJoCo's contact forces, sole frame), on the samples where it
  carries at least `walk.CONTACT_MIN_FORCE`. The plan keeps it `cop_margin` inside the sole; the
  simulator cannot put it outside the sole, so an excursion shows as the CoP beyond the margin
  (`cop_outside_margin`: fraction of stance samples, `cop_excursion_m`: the largest distance past
  the margin rectangle) and at the very edge, where the foot starts to roll (`cop_at_edge`: within
  5 mm of it).
- tracking error: |q - q_ref| over the 12 joints and all samples, p95 and max [rad], q_ref being the
  plan's reference (blended at the step switches); with balance feedback also against the commanded
  target q_ref + dq (`servo_p95_rad`) and the size of the correction dq (`correction_p95_rad`).
- trailing load: the plan lifts the trailing sole at the step's start (no double support); the share
  of the weight that sole still carries over the first `TRAILING_WINDOW` of each step (its normal
  force over both soles', from 10 ms on: the switch itself aside), the largest over the steps
  (`trailing_load_max`) and the step it is largest in. A sole that keeps pushing on the floor is a
  lift-off that failed (docs/simulation.md, "The trailing sole at lift-off").
- speed: achieved = forward (world x) pelvis displacement / elapsed time; desired = sum of the
  executed steps' step lengths / sum of their durations (the footprints advance one step length per
  step). Only for walks that did not fall.
"""
from __future__ import annotations

import math

import numpy as np

from gtl_pipeline.robots import talos

from .walk import CONTACT_MIN_FORCE, WalkLog

EDGE_BAND = 0.005  # m
TRAILING_WINDOW = 0.15  # fraction of each step over which the trailing sole's load is measured


def walk_metrics(log: WalkLog, cop_margin: float = 0.02) -> dict:
    n = len(log.t)
    idx = np.arange(n)
    st = log.stance.astype(int)
    cop = log.cop[idx, st]  # [n, 2] the stance sole's CoP
    loaded = log.normal_force[idx, st] > CONTACT_MIN_FORCE
    hl, hw = talos.SOLE_HALF_LENGTH, talos.SOLE_HALF_WIDTH
    c = cop[loaded]
    if len(c):
        past = np.maximum(np.abs(c) - np.array([hl - cop_margin, hw - cop_margin]), 0.0)
        outside = np.any(past > 0, axis=1)
        edge = np.any(np.abs(c) > np.array([hl - EDGE_BAND, hw - EDGE_BAND]), axis=1)
        excursion = float(np.max(np.linalg.norm(past, axis=1)))
        frac_out, frac_edge = float(outside.mean()), float(edge.mean())
    else:
        excursion = frac_out = frac_edge = math.nan
    err = np.abs(log.q - log.q_ref)
    dq = log.correction if log.correction is not None and len(log.correction) == n else np.zeros_like(log.q)
    out = {
        "fell": bool(log.fell), "fall_time_s": log.fall_time, "steps_planned": None,
        "steps_completed": int(log.steps_completed),
        "tracking_p95_rad": float(np.percentile(err, 95)) if n else math.nan,
        "tracking_max_rad": float(err.max()) if n else math.nan,
        "servo_p95_rad": float(np.percentile(np.abs(log.q - log.q_ref - dq), 95)) if n else math.nan,
        "correction_p95_rad": float(np.percentile(np.abs(dq), 95)) if n else math.nan,
        "cop_outside_margin": frac_out, "cop_at_edge": frac_edge, "cop_excursion_m": excursion,
        "torque_saturated": float(np.mean(log.saturated > 0)) if n else math.nan,
        **trailing_load(log),
        "achieved_speed": math.nan, "desired_speed": math.nan, "speed_ratio": math.nan,
    }
    if not log.fell and n > 1 and log.desired_time > 0:
        elapsed = float(log.t[-1] - log.t[0])
        out["achieved_speed"] = float(log.base_q[-1, 0] - log.base_q[0, 0]) / elapsed
        out["desired_speed"] = log.desired_distance / log.desired_time
        out["speed_ratio"] = out["achieved_speed"] / out["desired_speed"]
    return out


def trailing_load(log: WalkLog) -> dict:
    """The trailing sole's share of the weight early in each step (module docstring)."""
    loads = []
    for k, t0 in enumerate(log.step_start):
        T = log.steps[k].T if k < len(log.steps) else math.nan
        w = (log.step_index == k) & (log.t - t0 >= 0.01) & (log.t - t0 <= TRAILING_WINDOW * T)
        total = log.normal_force[w].sum()
        swing = 1 - int(k % 2)
        loads.append(float(log.normal_force[w, swing].sum() / total) if total > 0 else math.nan)
    finite = [x for x in loads if math.isfinite(x)]
    worst = int(np.nanargmax(loads)) if finite else None
    return {"trailing_load_max": max(finite) if finite else math.nan, "trailing_load_worst_step": worst,
            "trailing_load_steps": loads}


def summarise(rows: list[dict]) -> dict:
    """Per-model summary over walks: fall-free rate, medians and the worst tracking / speed figures."""
    if not rows:
        return {"walks": 0}
    ok = [r for r in rows if not r["fell"]]
    speed = np.array([r["speed_ratio"] for r in ok], float)

    def med(key, rs=rows):
        v = np.array([r[key] for r in rs], float)
        v = v[np.isfinite(v)]
        return float(np.median(v)) if len(v) else math.nan

    return {
        "walks": len(rows), "no_fall": len(ok), "no_fall_rate": len(ok) / len(rows),
        "steps_completed_median": med("steps_completed"),
        "tracking_p95_rad_median": med("tracking_p95_rad"),
        "tracking_p95_rad_no_fall_median": med("tracking_p95_rad", ok) if ok else math.nan,
        "cop_outside_margin_median": med("cop_outside_margin"), "cop_at_edge_median": med("cop_at_edge"),
        "cop_excursion_m_median": med("cop_excursion_m"),
        "speed_ratio_median": float(np.median(speed)) if len(speed) else math.nan,
        "speed_within_5pct": float(np.mean(np.abs(speed - 1) <= 0.05)) if len(speed) else math.nan,
        "torque_saturated_median": med("torque_saturated"),
        "correction_p95_rad_median": med("correction_p95_rad") if "correction_p95_rad" in rows[0] else math.nan,
        "no_fall_interval_95": binomial_interval(len(ok), len(rows)),
    }


def binomial_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Clopper-Pearson (exact) interval of a rate k / n: the p where P(X >= k | p) or P(X <= k | p)
    is (1 - confidence) / 2, by bisection on the binomial tail."""
    if n <= 0:
        return (math.nan, math.nan)
    a = (1.0 - confidence) / 2

    def cdf(x: int, p: float) -> float:  # P(X <= x)
        return sum(math.comb(n, i) * p ** i * (1 - p) ** (n - i) for i in range(0, x + 1))

    def solve(f, lo=0.0, hi=1.0):  # f increasing in p, root of f(p) = 0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if f(mid) < 0 else (lo, mid)
        return 0.5 * (lo + hi)

    low = 0.0 if k == 0 else solve(lambda p: (1 - cdf(k - 1, p)) - a)
    high = 1.0 if k == n else solve(lambda p: a - cdf(k, p))
    return (low, high)
