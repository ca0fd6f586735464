"""What one solve returns: below both the problem interface (base.py) and the solver that fills it
(solver.py), so that neither imports the other for it."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class SolveResult:
    """One solve, numpy only: small enough to send back from a worker process."""

    X: np.ndarray
    T: float
    U: np.ndarray
    status: str
    outcome: str
    iterations: int
    solve_time_s: float  # CPU seconds of the solving process
    wall_time_s: float
    cost: float  # J, un-normalised
    guide_distance: float  # D (NaN when unguided)
    start: str = "cold"
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    scalars: dict[str, float] = field(default_factory=dict)
    w: np.ndarray | None = None
    lam_g: np.ndarray | None = None
    lam_x: np.ndarray | None = None

    @property
    def success(self) -> bool:
        return self.outcome in ("solved", "acceptable")  # not "failed", not "infeasible" (a multi-start verdict)
