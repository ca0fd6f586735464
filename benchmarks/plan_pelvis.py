"""The pelvis and CoM of planned steps, as the validator reconstructs them (Pinocchio, base from the stance sole).

    python benchmarks/plan_pelvis.py DIR/walk_seed3_*_steps10.npz [--step 0]

For each walk file of `closed_loop.py balance --plans DIR` (simulation/plan_store.py: data only), one
line per walk in the order of its task's pelvis_sway: the pelvis's lateral position at lift-off, its
largest and smallest and at touchdown, the CoM's lateral range (all / step_width, the stance sole
centre at 0, the swing sole at -1), the largest tilt from the vertical, lateral lean (roll) and forward
lean (pitch) of the pelvis, the trailing (swing) sole's lowest corner 5, 10 and 15% into the step
[mm above the terrain line: how fast it lifts off], and whether the plan converged. Written to see
what the optimum does at a low pelvis_sway (docs/simulation.md, "Which walks fall" and "The trailing
sole at lift-off").
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from gtl_pipeline.problems.talos_walk.morphology import morphology  # noqa: E402
from gtl_pipeline.problems.talos_walk.profile import swing_profile  # noqa: E402
from gtl_pipeline.problems.talos_walk.validator import frame_placements, ground_frame, sole_corners, stance_dynamics  # noqa: E402
from gtl_pipeline.robots import talos  # noqa: E402
from gtl_pipeline.robots.legs_model import ModelCache  # noqa: E402
from gtl_pipeline.simulation.plan_store import PlanStoreError, load_walk  # noqa: E402


def pelvis_motion(cache: ModelCache, step) -> dict:
    """Lateral pelvis and CoM motion (/ step_width) and the pelvis's leans of one PlannedStep."""
    tau = dict(step.tau)
    wm = cache.get(**morphology(tau))
    g, up, _ = ground_frame(tau)
    wm.model.gravity = pin.Motion(g, np.zeros(3))
    sd = stance_dynamics(wm, step.X, step.T)
    M = [pin.XYZQUATToSE3(q[:7]) for q in sd.q]
    y = np.array([m.translation[1] for m in M]) / tau["step_width"]
    z_axis = np.array([m.rotation[:, 2] for m in M])
    com = np.array([pin.centerOfMass(wm.model, wm.data, q)[1] for q in sd.q]) / tau["step_width"]
    Mr = frame_placements(wm, sd.q, wm.right)
    lowest = np.array([sole_corners(M, talos.SOLE_HALF_LENGTH, talos.SOLE_HALF_WIDTH)[:, 2].min() for M in Mr])
    line, _ = swing_profile(sd.t / step.T, float(tau.get("clearance", 0.0)), float(tau.get("step_height", 0.0)),
                            float(tau.get("apex_timing", 0.5)))
    lift = {f"lift_{int(100 * f)}": 1000 * float(np.interp(f * step.T, sd.t, lowest - line)) for f in (0.05, 0.10, 0.15)}
    return {"sway": tau["pelvis_sway"], "y_start": y[0], "y_max": y.max(), "y_min": y.min(), "y_end": y[-1],
            "com_max": com.max(), "com_min": com.min(),
            "tilt": float(np.arccos(np.clip(z_axis @ up, -1, 1)).max()),
            "roll": float(np.arcsin(np.clip(np.abs(z_axis[:, 1]), 0, 1)).max()),
            "pitch": float(np.arcsin(np.clip(z_axis[:, 0], -1, 1)).max()), "converged": step.converged, **lift}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="+")
    ap.add_argument("--step", type=int, default=0, help="which step of each walk (default: the first)")
    args = ap.parse_args(argv)
    cache, rows = ModelCache(), []
    for f in args.files:
        try:
            rec = load_walk(f)
        except PlanStoreError as exc:
            print(f"{exc}", file=sys.stderr)
            raise SystemExit(2) from None
        if not 0 <= args.step < len(rec["steps"]):
            print(f"{f}: no step {args.step} (it has {len(rec['steps'])})", file=sys.stderr)
            raise SystemExit(2)
        rows.append((Path(f).name, pelvis_motion(cache, rec["steps"][args.step])))
    print("sway   | pelvis y / W: lift-off  max  min  touchdown | CoM y / W: max  min | tilt  roll  pitch [rad] | "
          "trailing corner at 5/10/15% [mm] | converged | walk")
    for name, r in sorted(rows, key=lambda x: x[1]["sway"]):
        print(f"{r['sway']:.3f}  | {r['y_start']:+.2f} {r['y_max']:+.2f} {r['y_min']:+.2f} {r['y_end']:+.2f} | "
              f"{r['com_max']:+.2f} {r['com_min']:+.2f} | {r['tilt']:.3f} {r['roll']:.3f} {r['pitch']:+.3f} | "
              f"{r['lift_5']:.1f} {r['lift_10']:.1f} {r['lift_15']:.1f} | {r['converged']} | {name}")


if __name__ == "__main__":
    main()
