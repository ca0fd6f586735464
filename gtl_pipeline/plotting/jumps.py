"""Discontinuities of the map task -> optimum on a grid or along a sweep (the paper's Fig. 4), from
arrays only (numpy; no solves): what `gtl report` counts on its map and sweep and what the figures
of this package mark. A problem may re-export them with its own threshold (problems/<name>/jumps.py).

* Along a fine 1-D sweep a jump is an adjacent difference above ``thr`` (norm-inf over the
  channels and samples given): `sweep_jumps`, which also applies the map's trend rule below along
  the line (``trend_jumps``): where the optimum is steep the plain rule counts every pair even at
  fine spacing.
* On a coarse 2-D grid a smooth map already moves by more than ``thr`` between neighbouring cells,
  so the plain rule counts slopes, not jumps. `map_jumps` reports it (``above_thr``) and, as the
  discontinuities, the pairs whose difference is not explained by the trend of the grid line
  through them: the difference vector Delta_i = Q_i+1 - Q_i compared with the nearer of its
  neighbours along the same line, e_i = min_n ||Delta_i - Delta_n||_inf. A smooth map has
  e_i = O(h^2) (second differences); a jump J between two cells has e_i ~ ||J||. A pair is a jump
  when its difference exceeds ``thr`` and e_i exceeds both ``thr`` and half the difference (the
  neighbours' trend explains less than half of it). A pair with no converged neighbour pair on its
  line cannot be told apart and is counted as a jump candidate (``unresolved``). A fine 1-D sweep
  across a pair confirms it.
"""
from __future__ import annotations

import numpy as np

JUMP = 0.01  # rad: the paper's tolerance


def _diff(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a, float) - np.asarray(b, float))))


def sweep_jumps(x, Q, ok=None, thr: float = JUMP) -> dict:
    """Adjacent differences of a 1-D sweep Q [n, ...] (rows of non-converged values skipped: the
    pair spans the gap). Returns the midpoints of the pairs above thr, the differences and the
    index pairs."""
    x = np.asarray(x, float)
    Q = np.asarray(Q, float)
    ok = np.ones(len(x), bool) if ok is None else np.asarray(ok, bool)
    idx = np.nonzero(ok)[0]
    d = np.array([_diff(Q[i], Q[j]) for i, j in zip(idx[:-1], idx[1:])])
    pairs = [(int(i), int(j)) for i, j in zip(idx[:-1], idx[1:])]
    jumps = [k for k, v in enumerate(d) if v > thr]
    # the map's rule along the line: the difference not explained by the neighbouring pairs' trend
    D = [Q[j] - Q[i] for i, j in pairs]
    trend = []
    for k, v in enumerate(d):
        nb = [D[n] for n in (k - 1, k + 1) if 0 <= n < len(D)]
        if v > thr and nb:
            exc = min(float(np.max(np.abs(D[k] - n))) for n in nb)
            if exc > max(thr, 0.5 * v):
                trend.append(k)
    return {"diff": d.tolist(), "pairs": pairs, "jumps": [0.5 * (x[pairs[k][0]] + x[pairs[k][1]]) for k in jumps],
            "jump_pairs": [pairs[k] for k in jumps], "jump_sizes": [float(d[k]) for k in jumps],
            "trend_jumps": [0.5 * (x[pairs[k][0]] + x[pairs[k][1]]) for k in trend],
            "trend_jump_pairs": [pairs[k] for k in trend],
            "trend_jump_sizes": [float(d[k]) for k in trend],
            "median_diff": float(np.median(d)) if len(d) else float("nan"),
            "max_diff": float(np.max(d)) if len(d) else float("nan")}


def map_jumps(Q, ok, thr: float = JUMP) -> dict:
    """Discontinuities of a grid map Q [G1, G2, ...] (ok [G1, G2]: cells with an optimum).

    Returns ``pairs`` (adjacent converged pairs), ``above_thr`` (their difference > thr),
    ``jumps`` [(i, j, i2, j2, difference, excess)] and ``unresolved`` (pairs above thr without a
    neighbour pair on their line)."""
    Q = np.asarray(Q, float)
    ok = np.asarray(ok, bool)
    G1, G2 = ok.shape
    pairs, above, jumps, unresolved = 0, 0, [], []
    for axis in (0, 1):
        for i in range(G1):
            for j in range(G2):
                i2, j2 = (i + 1, j) if axis == 0 else (i, j + 1)
                if i2 >= G1 or j2 >= G2 or not (ok[i, j] and ok[i2, j2]):
                    continue
                pairs += 1
                D = Q[i2, j2] - Q[i, j]
                dist = float(np.max(np.abs(D)))
                if dist <= thr:
                    continue
                above += 1
                nb = []  # the neighbouring pairs on the same grid line: (i-1 -> i) and (i2 -> i2+1)
                for (a, b), (c, e) in ((((i - 1, j) if axis == 0 else (i, j - 1)), (i, j)),
                                       ((i2, j2), ((i2 + 1, j2) if axis == 0 else (i2, j2 + 1)))):
                    if min(a, b) >= 0 and c < G1 and e < G2 and a < G1 and b < G2 and ok[a, b] and ok[c, e]:
                        nb.append(Q[c, e] - Q[a, b])
                if not nb:
                    unresolved.append((i, j, i2, j2, dist))
                    continue
                exc = min(float(np.max(np.abs(D - n))) for n in nb)
                if exc > max(thr, 0.5 * dist):
                    jumps.append((i, j, i2, j2, dist, exc))
    return {"pairs": pairs, "above_thr": above, "jumps": jumps, "unresolved": unresolved}


def largest_change(Qa, Qb) -> tuple[int, int]:
    """(sample index, channel index) where two trajectories [L_T, C] differ most."""
    D = np.abs(np.asarray(Qa, float) - np.asarray(Qb, float))
    t, j = np.unravel_index(int(np.nanargmax(D)), D.shape)
    return int(t), int(j)
