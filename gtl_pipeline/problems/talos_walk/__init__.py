"""Periodic flat-foot walking of Talos' legs (12 joints), morphology in the task."""
from gtl_pipeline.problems.bundle import ErrorMetric, ProblemBundle

from .problem import OPTIONS, TalosWalkProblem

BUNDLE = ProblemBundle(
    name="talos_walk",
    problem="gtl_pipeline.problems.talos_walk.problem:TalosWalkProblem",
    validator="gtl_pipeline.problems.talos_walk.validator:VALIDATOR",
    metric=ErrorMetric(unit="rad", channels=None),  # the 12 joint positions
    trajectory_figure="gtl_pipeline.problems.talos_walk.figures:trajectory_figure",
    report_channels=("leg_left_5_joint", "leg_right_5_joint"),  # the ankle pitch joints (the paper's Fig. 3)
    sweep_parameter="step_length",
    smoke_options={"knots": 8, "L_T": 50, "interior_wrench": True},  # 8 knots: the wrench between knots too
    # Ipopt on the compiled blocks (the default) with the linear-acceleration scheme, and on the SX
    # graph with the trapezoidal one (the SX path is also checked against the compiled blocks in
    # tests/test_solver_layer.py; SX here spares the suite one more compile). sqpmethod (osqp crashes
    # the process, qrqp does not finish) and fatrop (the NLP is not in stage order) are not
    # compatible: benchmarks/bench_walk.py --levers records them.
    solver_variants=({}, {"scheme": "trapezoidal", "interior_wrench": False, "interior_torque": False,
                          "solver": {"codegen": "off"}}),
    doc=__doc__,
)

__all__ = ["BUNDLE", "OPTIONS", "TalosWalkProblem"]
