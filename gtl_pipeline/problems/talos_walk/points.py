"""Where between two knots a group of the walking NLP's path rows holds (problem.interior_*).

Kept apart from the transcription so that reading a config (problem.py's checks) imports no CasADi.
"""
from __future__ import annotations

from gtl_pipeline.checks import check, is_number


def interior_fractions(value, where: str = "problem.interior_*") -> tuple[float, ...]:
    """The fractions of an interval where a group of path rows holds: false -> none, true -> the
    midpoint, a list -> those points (strictly increasing, inside (0, 1))."""
    if isinstance(value, bool):
        return (0.5,) if value else ()
    ok = isinstance(value, (list, tuple)) and len(value) > 0 and all(
        is_number(x) and 0 < float(x) < 1 for x in value)
    ok = ok and all(float(a) < float(b) for a, b in zip(value, value[1:]))
    check(ok, where, "must be true, false or a strictly increasing list of fractions in (0, 1)")
    return tuple(float(x) for x in value)
