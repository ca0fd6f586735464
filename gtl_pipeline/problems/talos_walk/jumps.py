"""Discontinuities of the walking map task -> optimum on a grid or along a sweep (issue 16, the
paper's Fig. 4).

The counting itself is problem-free and lives in `gtl_pipeline/plotting/jumps.py` (what `gtl
report --map` and its sweep count too); re-exported here for `benchmarks/walk_sweeps.py` and the
walking tests. What is walking-specific: the threshold (0.01 rad, norm-inf over the 12 joint
positions of the optimum's samples) and `largest_change` over those 12 joints. On the walking map
the optimum moves by ~0.03 rad per 0.004 of pelvis_sway and by ~0.2 rad over the duration range,
so on a coarse grid the plain 0.01 rad rule counts slopes; the trend rule (`map_jumps`) gives the
candidates, a fine 1-D sweep across a pair confirms one.
"""
from __future__ import annotations

import numpy as np

from gtl_pipeline.plotting.jumps import JUMP, map_jumps, sweep_jumps
from gtl_pipeline.plotting.jumps import largest_change as _largest_change

__all__ = ["JUMP", "largest_change", "map_jumps", "sweep_jumps"]


def largest_change(Qa, Qb, state_names=None) -> tuple[int, int]:
    """(sample index, joint index) where two optima [L_T, >= 12] differ most in joint position."""
    return _largest_change(np.asarray(Qa, float)[:, :12], np.asarray(Qb, float)[:, :12])
