"""Analyses of trained and untrained protocols."""

from protocolscope.analysis.channel import (
    Capacity,
    ConvergenceCheck,
    Levels,
    capacity_convergence,
    channel_capacity,
    distinguishable_levels,
    dru_density,
    dru_log_density,
    dru_support,
    plot_dru_density,
)

__all__ = [
    "Capacity",
    "ConvergenceCheck",
    "Levels",
    "capacity_convergence",
    "channel_capacity",
    "distinguishable_levels",
    "dru_density",
    "dru_log_density",
    "dru_support",
    "plot_dru_density",
]
