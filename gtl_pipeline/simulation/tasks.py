"""Task sequences for a walk: one patient and gait per walk, some parameters changing from step to step.

Every value is drawn from the central `fraction` of each task range (the issue's "central 90%").
The parameters in `vary` (default: step length and duration, i.e. the speed L/T) take a new value
at every step, a bounded random walk (at most `max_change` of the central range per step), so that
successive steps differ as a user's requests would. `fixed` pins parameters for the whole walk: by
default a flat, level floor (step_height = 0, ground_slope = 0), the ground the simulator builds.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

DEFAULT_VARY = ("step_length", "duration")
FLAT_FLOOR = {"step_height": 0.0, "ground_slope": 0.0}


def central_ranges(task_space, fraction: float = 0.9) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.asarray(task_space.low, float), np.asarray(task_space.high, float)
    pad = 0.5 * (1.0 - fraction) * (hi - lo)
    return lo + pad, hi - pad


def sample_walk(task_space, n_steps: int, rng: np.random.Generator, *, vary: Sequence[str] = DEFAULT_VARY,
                fixed: Mapping[str, float] | None = None, fraction: float = 0.9,
                max_change: float = 0.3) -> list[dict[str, float]]:
    """n_steps task dicts (task-space order); see the module docstring."""
    names = list(task_space.names)
    fixed = dict(FLAT_FLOOR if fixed is None else fixed)
    unknown = [n for n in list(vary) + list(fixed) if n not in names]
    if unknown:
        raise ValueError(f"task parameters {unknown} are not in the task space ({names})")
    lo, hi = central_ranges(task_space, fraction)
    base = rng.uniform(lo, hi)
    for n, v in fixed.items():
        base[names.index(n)] = float(v)
    idx = [names.index(n) for n in vary]
    cur = base.copy()
    out = []
    for _ in range(int(n_steps)):
        out.append(dict(zip(names, cur.tolist())))
        step = rng.uniform(-1.0, 1.0, len(idx)) * max_change * (hi[idx] - lo[idx])
        cur = cur.copy()
        cur[idx] = np.clip(cur[idx] + step, lo[idx], hi[idx])
    return out
