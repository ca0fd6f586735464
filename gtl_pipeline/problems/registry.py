"""Problem name -> class. A new problem registers here and gets the whole pipeline for free."""
from __future__ import annotations

import importlib

from gtl_pipeline.config import ConfigError

PROBLEMS = {
    "swingup": "gtl_pipeline.problems.swingup:SwingUpProblem",
    "talos_walk": "gtl_pipeline.problems.talos_walk:TalosWalkProblem",
}


def problem_class(name: str):
    if name not in PROBLEMS:
        raise ConfigError(f"problem.name: unknown problem {name!r} (known: {', '.join(PROBLEMS)})")
    module, _, cls = PROBLEMS[name].partition(":")
    return getattr(importlib.import_module(module), cls)


def make_problem(section: dict):
    """Build a problem from the `problem:` section of a config (validated by the problem itself)."""
    if not isinstance(section, dict) or "name" not in section:
        raise ConfigError("problem.name: required")
    return problem_class(section["name"])(section)
