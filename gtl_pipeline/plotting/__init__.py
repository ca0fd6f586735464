"""Figures drawn on given matplotlib Axes (never `show()`), from arrays only: no problem, storage or
orchestrator is imported here. A problem's own figures live next to it (problems/<name>/figures.py)."""
from .core import plot_error_histogram, plot_prediction_vs_reference, plot_states, trajectory_figure

__all__ = ["plot_states", "plot_prediction_vs_reference", "plot_error_histogram", "trajectory_figure"]
