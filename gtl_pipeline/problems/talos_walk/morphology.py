"""A walking task's morphology and the NLP's variable scales: what the problem, its transcription,
its validator and its figures all read (below each of them, so none imports another for it)."""
from __future__ import annotations

from typing import Mapping

from gtl_pipeline.robots.talos import patient_morphology

NJ = 12  # actuated leg joints
F_SCALE = 100.0  # stance wrench variables are in units of 100 N (N m)
L_SCALE = 10.0  # impact impulse variables are in units of 10 N s

# Task parameters (names of the problem's task space) -> keyword of talos.load_talos_legs.
MORPHOLOGY_PARAMS = {"thigh_scale": "thigh_scale", "shank_scale": "shank_scale", "payload_mass": "payload_kg"}
PATIENT_PARAMS = ("height", "weight", "thigh_length", "shank_length")


def morphology(tau: Mapping[str, float]) -> dict:
    """The morphology of a task (keywords of `talos.load_talos_legs`), read by the task space's own
    parameter names: the patient parameters (height, weight, thigh / shank lengths) or the scales."""
    if all(n in tau for n in PATIENT_PARAMS):
        return patient_morphology(*(float(tau[n]) for n in PATIENT_PARAMS))
    return {kw: float(tau[name]) for name, kw in MORPHOLOGY_PARAMS.items() if name in tau}
