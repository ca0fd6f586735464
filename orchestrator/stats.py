"""Small statistics of solved batches that iteration summaries and evaluations report."""
from __future__ import annotations

import numpy as np


def guidance_stats(batch, cost_scale: float, rho: float) -> dict:
    """rho * D / (J / J0): how hard the guidance pulls against optimality (median over solved tasks)."""
    ok = (batch.converged) & np.isfinite(batch.guide_distance)
    if not ok.any() or rho == 0:
        return {}
    ratio = rho * batch.guide_distance[ok] / (batch.cost[ok] / cost_scale)
    return {"rho": rho, "median_rho_D_over_J": float(np.median(ratio)), "p90_rho_D_over_J": float(np.percentile(ratio, 90)),
            "median_D": float(np.median(batch.guide_distance[ok]))}
