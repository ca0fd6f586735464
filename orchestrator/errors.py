"""Errors of the orchestrator's stages that a user can act on (the CLI prints each as one line)."""
from __future__ import annotations


class StageError(Exception):
    """A stage cannot go on, for a reason the user can act on."""


class NotEnoughSolvesError(StageError):
    """Too few successful solves to fit a network on."""
