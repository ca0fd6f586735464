"""Test-only problems that fail on purpose (tests/test_faults.py).

The tests run the real CLI with GTL_PROBLEM_PLUGINS=tests.faulty_problems, so the spawned workers
import this module too (see gtl_pipeline/problems/registry.py) and find the same problems.
"""
from __future__ import annotations

from gtl_pipeline.problems.bundle import ProblemBundle
from gtl_pipeline.problems.registry import register
from gtl_pipeline.problems.swingup.problem import SwingUpProblem


class BrokenSwingUp(SwingUpProblem):
    """Its NLP cannot be built: every shard fails inside the worker (a bug in a problem plugin)."""

    name = "swingup_broken"

    def transcribe(self):
        raise RuntimeError("swingup_broken: deliberately broken transcription")


class HopelessSwingUp(SwingUpProblem):
    """Ipopt gets a single iteration: every solve fails (recorded, not raised), nothing to train on."""

    name = "swingup_hopeless"

    solver_defaults = {"ipopt": {**SwingUpProblem.solver_defaults["ipopt"], "max_iter": 1}}


for _cls in (BrokenSwingUp, HopelessSwingUp):
    register(ProblemBundle(name=_cls.name, problem=f"{__name__}:{_cls.__name__}"))
