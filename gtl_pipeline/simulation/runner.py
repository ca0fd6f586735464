"""Walks end to end: task sequences -> planned steps (a source) -> MuJoCo -> metrics."""
from __future__ import annotations

import time
from typing import Callable, Sequence

import numpy as np

from .balance import BalanceFeedback, BalanceGains
from .controller import JointTracker
from .metrics import walk_metrics
from .model import SimModel, morphology_of
from .tasks import sample_walk
from .walk import DEFAULT_LIFT_ASSIST, PlannedStep, WalkLog, simulate_walk


def walk_sequences(task_space, n_walks: int, n_steps: int, seed: int, **kw) -> list[list[dict]]:
    """The same task sequences for every model (one generator per walk, seeded by (seed, walk))."""
    return [sample_walk(task_space, n_steps, np.random.default_rng([int(seed), w]), **kw) for w in range(n_walks)]


def run_walk(tasks: Sequence[dict], source: Callable[[dict], PlannedStep], *, cop_margin: float = 0.02,
             controller_gains: dict | None = None, sim_cache: dict | None = None,
             balance: BalanceGains | None = None,
             lift_assist: float = DEFAULT_LIFT_ASSIST) -> tuple[WalkLog, dict, SimModel]:
    """Plan every step of one task sequence with `source`, then simulate the walk (joint tracking,
    plus the balance feedback of `balance.py` with these gains unless None). A source with a
    `plan_walk(tasks)` (OptimumSource) plans the walk as a whole (fallbacks, transitions); a failed
    solve is executed only where the source says so (`allow_unconverged`). `lift_assist`: the
    trailing sole's early lift in the controller (`walk.simulate_walk`; 0: the plan's references alone)."""
    t0 = time.perf_counter()
    steps = source.plan_walk(tasks) if hasattr(source, "plan_walk") else [source(t) for t in tasks]
    plan_s = time.perf_counter() - t0
    morph = morphology_of(tasks[0])
    key = repr(sorted((k, repr(v)) for k, v in morph.items()))
    if sim_cache is not None and key in sim_cache:
        sim = sim_cache[key]
    else:
        sim = SimModel.build(morph)
        if sim_cache is not None:
            sim_cache.clear()  # one morphology per walk: keep the last one only
            sim_cache[key] = sim
    ctrl = JointTracker.default(sim, **(controller_gains or {}))
    t1 = time.perf_counter()
    log = simulate_walk(sim, steps, ctrl, balance=None if balance is None else BalanceFeedback(sim, balance),
                        execute_unconverged=bool(getattr(source, "allow_unconverged", True)), lift_assist=lift_assist)
    m = walk_metrics(log, cop_margin=cop_margin)
    m.update(steps_planned=len(steps), plan_wall_s=plan_s, sim_wall_s=time.perf_counter() - t1,
             plans_converged=[s.converged for s in steps],
             plans_fallback=[s.fallback for s in steps], plans_transition=[bool(s.transition) for s in steps])
    return log, m, sim
