"""Cart-pole swing-up: the fast problem (tens of ms per solve) with a switching surface at theta0 = 0."""
from gtl_pipeline.problems.bundle import ErrorMetric, ProblemBundle

from .problem import G, OPTIONS, SwingUpProblem, cartpole_dynamics

BUNDLE = ProblemBundle(
    name="swingup",
    problem="gtl_pipeline.problems.swingup.problem:SwingUpProblem",
    validator="gtl_pipeline.problems.swingup.validator:VALIDATOR",
    metric=ErrorMetric(unit="rad", channels=("pole_theta",)),
    trajectory_figure="gtl_pipeline.problems.swingup.figures:trajectory_figure",
    report_channels=("pole_theta", "cart_x"),
    sweep_parameter="initial_angle",  # the swing direction flips at 0: the switching surface
    smoke_options={"intervals": 30, "L_T": 64},
    switch_parameter="initial_angle",  # the swing direction flips at theta0 = 0
    doc=__doc__,
)

__all__ = ["BUNDLE", "G", "OPTIONS", "SwingUpProblem", "cartpole_dynamics"]
