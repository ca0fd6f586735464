"""Numerical re-check of stored or predicted trajectories, independent of the CasADi transcription.

Generic machinery only: a problem's own checks live next to it (problems/<name>/validator.py) and are
found through its bundle. Entry points: `validate_arrays` (one trajectory), `validate_batch`.
"""
from .api import summarize_reports, validate_arrays, validate_batch
from .base import Validator
from .report import Tolerances, ValidationReport

__all__ = ["Validator", "Tolerances", "ValidationReport", "validate_arrays", "validate_batch", "summarize_reports"]
