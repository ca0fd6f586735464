"""The result type shared by all validators."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields


@dataclass
class ValidationReport:
    """Outcome of re-checking one trajectory.

    ``violations`` maps a check name to a non-negative violation value in physical units (a residual
    or the amount by which a bound is exceeded; 0 when satisfied), ``limits`` maps the same names to
    the tolerance that value is compared with. ``passed`` is True iff every violation is finite and
    ``<=`` its limit. ``details`` holds informational values that are not checks (e.g. the minimum
    normal force, the CoP extent).
    """

    passed: bool
    violations: dict[str, float]
    limits: dict[str, float]
    details: dict[str, float] = field(default_factory=dict)

    @classmethod
    def from_checks(cls, violations: dict[str, float], limits: dict[str, float],
                    details: dict[str, float] | None = None) -> "ValidationReport":
        v = {k: float(x) for k, x in violations.items()}
        lim = {k: float(limits[k]) for k in v}
        passed = all(math.isfinite(v[k]) and v[k] <= lim[k] for k in v)
        return cls(passed=passed, violations=v, limits=lim,
                   details={k: float(x) for k, x in (details or {}).items()})

    @property
    def failed_checks(self) -> list[str]:
        """Names of the failed checks, worst (largest violation / limit) first."""
        bad = [k for k, x in self.violations.items() if not (math.isfinite(x) and x <= self.limits[k])]

        def ratio(k):
            x, lim = self.violations[k], self.limits[k]
            if not math.isfinite(x):
                return math.inf
            return x / lim if lim > 0 else math.inf

        return sorted(bad, key=ratio, reverse=True)

    def to_dict(self) -> dict:
        """JSON-serialisable (non-finite numbers become None)."""

        def clean(d):
            return {k: (x if math.isfinite(x) else None) for k, x in d.items()}

        return {"passed": bool(self.passed), "failed": self.failed_checks,
                "violations": clean(self.violations), "limits": clean(self.limits),
                "details": clean(self.details)}

    def summary(self) -> str:
        if self.passed:
            return "passed"
        return "failed: " + ", ".join(f"{k}={self.violations[k]:.3g} (limit {self.limits[k]:.3g})"
                                      for k in self.failed_checks)


class Tolerances:
    """Mixin for the frozen tolerance dataclasses: built from a plain dict (a config), unknown names rejected."""

    kind = "validation"

    @classmethod
    def from_dict(cls, d):
        if d is None:
            return cls()
        if isinstance(d, cls):
            return d
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown {cls.kind} tolerance {unknown[0]!r} (allowed: {', '.join(sorted(names))})")
        return cls(**dict(d))

    def to_dict(self) -> dict:
        return asdict(self)
