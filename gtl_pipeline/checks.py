"""Config checks shared by every section: each error names its field, and nothing here imports a solver.

`ConfigError` lives here (not in config.py) so that problems, executors and the config parser can all
raise it without importing each other.
"""
from __future__ import annotations

import math
import reprlib
from typing import Any

import numpy as np


class ConfigError(ValueError):
    """A config value is missing, unknown or out of range; the message starts with the field."""


REPR_LIMIT = 80  # characters of a rejected value an error message shows

_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxdict, _REPR.maxlist, _REPR.maxtuple, _REPR.maxset = 3, 6, 6, 6, 6
_REPR.maxstring = _REPR.maxother = _REPR.maxlong = REPR_LIMIT


def short_repr(value: Any, limit: int = REPR_LIMIT) -> str:
    """repr(value) cut to about `limit` characters, at a cost bounded by the limit too: a rejected
    value may be huge (a YAML alias bomb expands to gigabytes when printed in full)."""
    try:
        text = _REPR.repr(value)
    except Exception:  # noqa: BLE001 - a hostile __repr__: the type is enough
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[:limit - 3] + "..."


def check(cond: bool, field_name: str, msg: str) -> None:
    if not cond:
        raise ConfigError(f"{field_name}: {msg}")


def is_int(value: Any) -> bool:
    """An integer that is not a bool (YAML `true` must not pass for 1)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def is_number(value: Any) -> bool:
    """A real number (int or float, not bool, not a string)."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def check_int(field_name: str, value: Any, low: int | None = None, high: int | None = None) -> int:
    """An integer in [low, high] (either end may be open with None); returns it as int."""
    lo = "-inf" if low is None else low
    hi = "inf" if high is None else high
    if not is_int(value):
        raise ConfigError(f"{field_name}: must be an integer in [{lo}, {hi}], got {short_repr(value)}")
    if (low is not None and value < low) or (high is not None and value > high):
        raise ConfigError(f"{field_name}: must be an integer in [{lo}, {hi}], got {short_repr(value)}")
    return int(value)


def check_float(field_name: str, value: Any, low: float = -math.inf, high: float = math.inf, *,
                low_open: bool = False, high_open: bool = False) -> float:
    """A finite number in the given interval; returns it as float."""
    lb, rb = ("(" if low_open else "["), (")" if high_open else "]")
    ok = is_number(value) and math.isfinite(float(value))
    if ok:
        v = float(value)
        ok = (v > low if low_open else v >= low) and (v < high if high_open else v <= high)
    if not ok:
        raise ConfigError(f"{field_name}: must be a finite number in {lb}{low}, {high}{rb}, got {short_repr(value)}")
    return float(value)


def check_choice(field_name: str, value: Any, choices) -> Any:
    choices = list(choices)
    if not isinstance(value, str) or value not in choices:
        raise ConfigError(f"{field_name}: must be one of {', '.join(map(repr, choices))}, got {short_repr(value)}")
    return value


def check_mapping(field_name: str, value: Any, allow_none: bool = True) -> dict:
    """A mapping (a YAML section); None counts as empty when allowed."""
    if value is None and allow_none:
        return {}
    if not isinstance(value, dict):
        raise ConfigError(f"{field_name}: expected a mapping, got {type(value).__name__} {short_repr(value)}")
    return dict(value)
