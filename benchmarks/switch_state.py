"""The robot's joint state at each step switch of a simulated walk, against the plan (issue 17).

    python benchmarks/switch_state.py DIR/walkplan_full_seed3_000_steps10.npz [...] [--steps 3]

For each kept walk (benchmarks/closed_loop.py --plans DIR: one .npz per walk, data only), the walk is
executed as `closed_loop.py balance` does (joint PD + balance, the plans as kept) and, at each switch
to step k (t = the planned duration), the measured joint positions and velocities are compared, in
step k's left-stance frame, with step k's planned start (post-impact velocities) and with step
k-1's planned end (pre-impact velocities, mirrored); then the velocity error against the reference
0, 5, 10, 20, 40 and 80 ms after the switch. What it showed (docs/simulation.md, "A replan from the
measured state"): at the switch the robot is at the pre-impact velocities, 5 ms later at the plan's.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def main(argv=None) -> None:
    from gtl_pipeline.robots.mirror import mirror_q
    from gtl_pipeline.simulation.balance import BalanceFeedback, BalanceGains
    from gtl_pipeline.simulation.model import SimModel, morphology_of
    from gtl_pipeline.simulation.plan_store import PlanStoreError, load_walk
    from gtl_pipeline.simulation.walk import NJ, _mirrored, simulate_walk

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("plans", nargs="+", help="kept walks (.npz of closed_loop.py --plans)")
    ap.add_argument("--steps", type=int, default=3, help="switches reported per walk")
    args = ap.parse_args(argv)
    for path in args.plans:
        try:
            rec = load_walk(path)
        except PlanStoreError as exc:
            print(exc, file=sys.stderr)
            raise SystemExit(2) from None
        steps = rec["steps"]
        at_switch = {}

        def capture(k, state, step):
            at_switch[k] = state.copy()
            return None  # the plan is executed as kept

        sim = SimModel.build(morphology_of(rec["tasks"][0]))
        log = simulate_walk(sim, steps, balance=BalanceFeedback(sim, BalanceGains()), replan=capture,
                            execute_unconverged=True)
        print(f"{path}: {'fell in step ' + str(log.steps_completed + 1) if log.fell else 'walked'}")
        for k in sorted(at_switch)[:args.steps]:
            if k >= len(log.step_start):
                break
            st = at_switch[k]
            post = steps[k].X[0, NJ:2 * NJ]
            pre = mirror_q(steps[k - 1].X[-1, NJ:2 * NJ])
            dq = np.abs(st[:NJ] - steps[k].X[0, :NJ]).max()
            print(f"  switch to step {k}: positions {dq:.4f} rad from the plan's start; velocities "
                  f"{np.abs(st[NJ:] - post).max():.2f} rad/s from the plan's post-impact start, "
                  f"{np.abs(st[NJ:] - pre).max():.2f} from the previous step's pre-impact end "
                  f"(the plan's impact jump {np.abs(post - pre).max():.2f})")
            q_plan, v_plan, _ = _mirrored(steps[k], odd=bool(k % 2))
            grid = np.arange(len(v_plan))
            i0 = int(np.searchsorted(log.t, log.step_start[k]))
            after = []
            for ms in (0, 5, 10, 20, 40, 80):
                i = int(np.searchsorted(log.t, log.step_start[k] + ms / 1000 - 1e-9))
                if i >= len(log.t) or log.step_index[i] != k:
                    break
                s = (log.t[i] - log.step_start[k]) / steps[k].T * (len(v_plan) - 1)
                vp = np.array([np.interp(s, grid, v_plan[:, j]) for j in range(NJ)])
                after.append(f"+{1000 * (log.t[i] - log.t[i0]):.0f} ms {np.abs(log.v[i] - vp).max():.2f}")
            print("    velocity error vs the plan after the switch (max over joints, rad/s): " + ", ".join(after))


if __name__ == "__main__":
    main()
