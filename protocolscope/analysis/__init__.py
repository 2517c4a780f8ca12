"""Analyses of trained and untrained protocols."""

from protocolscope.analysis.activations import (
    Histogram,
    activation_histogram,
    bimodality,
    plot_activation_histograms,
    used_activations,
    used_message_mask,
)
from protocolscope.analysis.causal import (
    CausalInfluence,
    MessageAblation,
    causal_influence,
    communication_report,
    message_ablation,
)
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
from protocolscope.analysis.codes import (
    ColourDigitProtocol,
    DigitCode,
    code_ceiling,
    colour_digit_protocol,
    digit_code_table,
    map_decoder_accuracy,
)
from protocolscope.analysis.information import (
    InformationResult,
    message_state_information,
    plugin_mutual_information,
)
from protocolscope.analysis.switch_tree import (
    SwitchTree,
    fit_switch_tree,
    play_switch_policy,
    switch_decisions,
    switch_features,
    three_prisoner_protocol,
)

__all__ = [
    "Capacity",
    "CausalInfluence",
    "ColourDigitProtocol",
    "ConvergenceCheck",
    "DigitCode",
    "Histogram",
    "InformationResult",
    "Levels",
    "MessageAblation",
    "SwitchTree",
    "activation_histogram",
    "bimodality",
    "capacity_convergence",
    "causal_influence",
    "channel_capacity",
    "code_ceiling",
    "colour_digit_protocol",
    "communication_report",
    "digit_code_table",
    "distinguishable_levels",
    "dru_density",
    "dru_log_density",
    "dru_support",
    "fit_switch_tree",
    "map_decoder_accuracy",
    "message_ablation",
    "message_state_information",
    "play_switch_policy",
    "plot_activation_histograms",
    "plot_dru_density",
    "plugin_mutual_information",
    "switch_decisions",
    "switch_features",
    "three_prisoner_protocol",
    "used_activations",
    "used_message_mask",
]
