"""Figures drawn on given matplotlib Axes (never ``show()``); ``step_figure`` returns a new Figure."""
from .core import plot_error_histogram, plot_prediction_vs_reference, plot_states
from .swingup import plot_swingup

__all__ = ["plot_states", "plot_prediction_vs_reference", "plot_error_histogram", "plot_swingup",
           "plot_joint_angles", "plot_sagittal_stick_figure", "step_figure"]


def __getattr__(name):  # walking figures import Pinocchio: only on first use
    if name in ("plot_joint_angles", "plot_sagittal_stick_figure", "step_figure", "leg_points"):
        from . import walking

        return getattr(walking, name)
    raise AttributeError(name)
