"""Robot models: Talos legs (example-robot-data), reduction, morphology, CasADi translation, mirror map."""
from .mirror import mirror_base, mirror_full, mirror_joints, mirror_joints_casadi
from .talos import (
    GRAVITY,
    LEFT_SOLE_FRAME,
    LEG_JOINT_NAMES,
    PAYLOAD_OFFSET,
    RIGHT_SOLE_FRAME,
    SOLE_HALF_LENGTH,
    SOLE_HALF_WIDTH,
    half_sitting,
    joint_limits,
    load_talos_legs,
    urdf_path,
)

__all__ = [
    "GRAVITY", "LEFT_SOLE_FRAME", "LEG_JOINT_NAMES", "PAYLOAD_OFFSET", "RIGHT_SOLE_FRAME",
    "SOLE_HALF_LENGTH", "SOLE_HALF_WIDTH", "half_sitting", "joint_limits", "load_talos_legs",
    "urdf_path", "mirror_base", "mirror_full", "mirror_joints", "mirror_joints_casadi",
]
