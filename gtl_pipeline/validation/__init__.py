"""Numerical re-check of stored or predicted trajectories, independent of the CasADi transcription
(numpy for the swing-up, Pinocchio for walking). Entry points: ``validate_shard`` (``gtl validate``),
``validate_arrays`` (one trajectory by problem name) and the per-problem validators."""
from .api import (default_model_cache, summarize_reports, tolerances_for, validate_arrays, validate_batch,
                  validate_shard)
from .report import ValidationReport
from .swingup import SwingupTolerances, validate_swingup_trajectory
from .walking import ModelCache, WalkingTolerances, stance_dynamics, validate_walking_trajectory

__all__ = [
    "ValidationReport", "validate_arrays", "validate_batch", "validate_shard", "summarize_reports", "tolerances_for",
    "default_model_cache", "SwingupTolerances", "validate_swingup_trajectory",
    "ModelCache", "WalkingTolerances", "validate_walking_trajectory", "stance_dynamics",
]
