"""Each step of a walk re-solved from the state the robot is in when it starts (step-level feedback).

A planned walk (walk_plan.plan_walk) is open loop: step k starts where the plan says step k-1 ends,
and the joint tracker with the balance feedback absorbs whatever the robot did instead.
`StateReplanner` closes the loop once per step, as an exoskeleton's planner could: as step k
starts, the executor (`walk.simulate_walk(replan=...)`) hands it the measured joint state in the
step's left-stance frame, and it solves the step's task as the transition NLP of walk_plan
(`transition_bounds`) from that state (clipped into the NLP's variable bounds) to the planned
step's end on its task's periodic orbit, warm-started from the planned step. The stance sole is
assumed flat and still, which makes the joint state the whole state of the model.

velocity: ``measured`` fixes q0 and v0 to the measurement; ``planned`` fixes q0 to the measured
positions and v0 to the plan's (at the switch MuJoCo has not made the impact yet: the measured
velocities are the pre-impact ones, benchmarks/switch_state.py). end: ``orbit`` fixes the end on
the planned orbit (`orbit_ends`; where that is not known, the planned step is kept), ``free``
leaves it to the task's rows (landing, means over the step) alone. Knot 0's rows that the fixed
start alone decides (`START_ROWS`) are released. A solve that does not converge keeps the planned
step, and every call is recorded (`records`). Not real time (a solve is ~0.7 CPU s here): it
measures what a per-step replan would buy. Measured: nothing (docs/simulation.md, "A replan from
the measured state").
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .walk import NJ, PlannedStep
from .walk_plan import transition_bounds

VELOCITY_MODES = ("measured", "planned")
END_MODES = ("orbit", "free")
KEPT_END_UNKNOWN = "orbit end not known"  # a record's status where the planned step was kept unsolved
# knot-0 rows that the fixed start alone decides (with the base twist that the stance sole's rows
# make a function of it): a measured start violates them by a little (MuJoCo's soft contact leaves the
# trailing sole's corners moving down at a few mm/s), and nothing the solver can change fixes that
START_ROWS = ("trailing_foot_lift", "pelvis_tilt", "pelvis_yaw", "pelvis_roll")


def orbit_ends(steps: Sequence[PlannedStep]) -> list[np.ndarray | None]:
    """The state each executed step should end in (the start of the next step's orbit, in the next
    step's frame): a periodic step's own start; a transition step's task orbit, known as the next
    step's start where that step is on the same orbit (a periodic step of the same task or the
    transition out of it); None where it is not known (the end is then free)."""
    out: list[np.ndarray | None] = []
    for k, s in enumerate(steps):
        if not s.transition:
            out.append(np.asarray(s.X[0], float))
            continue
        nxt = steps[k + 1] if k + 1 < len(steps) else None
        same = nxt is not None and (nxt.transition or dict(nxt.tau) == dict(s.tau))
        out.append(np.asarray(nxt.X[0], float) if same else None)
    return out


@dataclass
class ReplanRecord:
    """One call: the step, whether the solve converged, its CPU s and iterations, how far the measured
    state was from the planned start (max |dq|, |dv|) and outside the bounds (clipped)."""

    k: int
    converged: bool
    cpu_s: float
    iterations: int
    dq_start: float
    dv_start: float
    clipped: float
    end_fixed: bool
    status: str = ""  # the solver's, or why no solve was made


class StateReplanner:
    """`replan` callable of one walk for `walk.simulate_walk` (module docstring)."""

    def __init__(self, problem, steps: Sequence[PlannedStep], *, velocity: str = "measured",
                 end: str = "orbit", max_iter: int = 150, solver=None):
        if velocity not in VELOCITY_MODES:
            raise ValueError(f"velocity must be one of {VELOCITY_MODES}, not {velocity!r}")
        if end not in END_MODES:
            raise ValueError(f"end must be one of {END_MODES}, not {end!r}")
        self.problem, self.velocity, self.max_iter = problem, velocity, int(max_iter)
        self.solver = solver if solver is not None else problem.build()
        self.end = end
        self.ends = orbit_ends(steps) if end == "orbit" else [None] * len(steps)
        self.records: list[ReplanRecord] = []
        groups = {n for n, _, _ in self.solver.tr.constraint_groups}
        self.release = tuple(n for n in START_ROWS if n in groups)

    def __call__(self, k: int, state: np.ndarray, step: PlannedStep) -> PlannedStep | None:
        pb, solver = self.problem, self.solver
        state = np.asarray(state, float)
        start = state.copy()
        if self.velocity == "planned":
            start[NJ:] = step.X[0, NJ:2 * NJ]
        names = pb.task_space.names
        tau = np.array([float(step.tau[n]) for n in names])
        lbw0, ubw0, _, _ = solver.tr.bounds(tau)
        clipped = float(np.max(np.maximum(lbw0[:2 * NJ] - start, start - ubw0[:2 * NJ]).clip(min=0)))
        dq = float(np.max(np.abs(state[:NJ] - step.X[0, :NJ])))
        dv = float(np.max(np.abs(state[NJ:] - step.X[0, NJ:2 * NJ])))
        end = self.ends[k]
        if end is None and self.end == "orbit":  # the orbit is not known (a walk's last transition): keep the plan
            self.records.append(ReplanRecord(k, False, 0.0, 0, dq, dv, clipped, False, KEPT_END_UNKNOWN))
            return None
        c0 = time.process_time()
        try:
            bounds = transition_bounds(pb, solver.tr, tau, start, end, start_tolerance=np.inf,
                                       release_at_start=self.release)
        except ValueError as exc:
            self.records.append(ReplanRecord(k, False, 0.0, 0, dq, dv, clipped, end is not None, str(exc)))
            return None
        res = solver.solve(tau, x0=pb.guess_from_trajectory(tau, step.X, step.T), bounds=bounds,
                           start="replan", max_iter=self.max_iter)
        self.records.append(ReplanRecord(k, bool(res.success), time.process_time() - c0, int(res.iterations),
                                         dq, dv, clipped, end is not None, str(res.status)))
        if not res.success:
            return None
        out = PlannedStep.from_solution(step.tau, res, source="optimum (replanned from the measured state)")
        return out.with_record(fallback=step.fallback, requested=step.requested, transition=step.transition)

    def summary(self) -> dict:
        r = self.records
        return {"calls": len(r), "converged": sum(x.converged for x in r),
                "cpu_s_median": float(np.median([x.cpu_s for x in r])) if r else None,
                "dq_start_median": float(np.median([x.dq_start for x in r])) if r else None,
                "dv_start_median": float(np.median([x.dv_start for x in r])) if r else None,
                "clipped_max": float(max((x.clipped for x in r), default=0.0)),
                "end_free": sum(not x.end_fixed and x.status != KEPT_END_UNKNOWN for x in r),
                "kept_end_unknown": sum(x.status == KEPT_END_UNKNOWN for x in r)}
