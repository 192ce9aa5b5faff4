"""Figures: one style (:mod:`.style`) and the closed-loop trajectory figure (:mod:`.runs`)."""

from flatmpc.plotting.runs import plot_runs, runs_figure
from flatmpc.plotting.style import axis_label, draw_limits, draw_reference

__all__ = ["axis_label", "draw_limits", "draw_reference", "plot_runs", "runs_figure"]
