"""Analyses of trained and untrained protocols: functions of episode records
(:mod:`protocolscope.episodes`) and of policies played through :mod:`protocolscope.execution.play`.
What reads run directories and checkpoints is one layer up, in :mod:`protocolscope.reports`.

The analyses that play a policy (:mod:`.causal`, :mod:`.switch_tree`, :mod:`.crossplay`)
load on first use of one of their names: importing this package, or reading a record,
loads no model, algorithm or training module (tests/test_import_graph.py).
"""

import importlib

from protocolscope.analysis.activations import (
    Histogram,
    Separation,
    activation_histogram,
    activation_separation,
    bimodality,
    heard_activations,
    plot_activation_histograms,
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
    reveal_value,
)
from protocolscope.analysis.compare import (
    BehaviourAgreement,
    CodeAgreement,
    ProtocolClusters,
    ProtocolComparison,
    SenderCode,
    cluster_protocols,
    code_agreement,
    compare_behaviour,
    compare_protocols,
    sender_code,
)
from protocolscope.analysis.information import (
    InformationResult,
    message_state_information,
    plugin_mutual_information,
)
from protocolscope.analysis.message_table import (
    MessageTable,
    message_table,
    most_informative_feature,
)
from protocolscope.analysis.metrics import (
    METRICS,
    MessageSamples,
    Metric,
    MetricContext,
    MetricResult,
    ProtocolMetrics,
    bag_of_symbols_disentanglement,
    bosdis_score,
    conditional_mutual_information,
    context_independence,
    context_independence_score,
    distinct_messages,
    instantaneous_coordination,
    message_entropy,
    message_samples,
    metric_names,
    mutual_information,
    posdis_score,
    positional_disentanglement,
    protocol_metrics,
    register_metric,
    signalling_information,
    speaker_consistency,
    topographic_similarity,
    topsim_score,
)
from protocolscope.analysis.timeline import (
    Timeline,
    first_crossing,
    formation_epoch,
    protocol_timeline,
)

__all__ = [
    "METRICS",
    "Metric",
    "MetricContext",
    "metric_names",
    "register_metric",
    "Capacity",
    "CausalInfluence",
    "CodeAgreement",
    "ColourDigitProtocol",
    "ConvergenceCheck",
    "DigitCode",
    "Histogram",
    "InformationResult",
    "Levels",
    "MessageAblation",
    "MessageSamples",
    "MessageTable",
    "MetricResult",
    "ProtocolClusters",
    "ProtocolComparison",
    "ProtocolMetrics",
    "SenderCode",
    "SwitchTree",
    "Timeline",
    "activation_histogram",
    "bag_of_symbols_disentanglement",
    "bimodality",
    "bosdis_score",
    "capacity_convergence",
    "causal_influence",
    "channel_capacity",
    "cluster_protocols",
    "compare_behaviour",
    "BehaviourAgreement",
    "code_agreement",
    "code_ceiling",
    "colour_digit_protocol",
    "communication_report",
    "compare_protocols",
    "conditional_mutual_information",
    "context_independence",
    "context_independence_score",
    "digit_code_table",
    "distinct_messages",
    "distinguishable_levels",
    "dru_density",
    "dru_log_density",
    "dru_support",
    "first_crossing",
    "fit_switch_tree",
    "formation_epoch",
    "instantaneous_coordination",
    "map_decoder_accuracy",
    "message_ablation",
    "message_entropy",
    "message_samples",
    "message_state_information",
    "message_table",
    "most_informative_feature",
    "mutual_information",
    "play_switch_policy",
    "plot_activation_histograms",
    "plot_dru_density",
    "plugin_mutual_information",
    "posdis_score",
    "positional_disentanglement",
    "protocol_metrics",
    "protocol_timeline",
    "reveal_value",
    "sender_code",
    "signalling_information",
    "speaker_consistency",
    "switch_decisions",
    "switch_features",
    "three_prisoner_protocol",
    "topographic_similarity",
    "topsim_score",
    "heard_activations",
    "activation_separation",
    "Separation",
]

#: the names of the analyses that play a policy, and their modules (loaded on first use)
_PLAYING = {
    "CrossPlay": "protocolscope.analysis.crossplay",
    "FormedFraction": "protocolscope.analysis.causal",
    "ProtocolFormed": "protocolscope.analysis.causal",
    "formed_fraction": "protocolscope.analysis.causal",
    "protocol_formed": "protocolscope.analysis.causal",
    "shuffle_test": "protocolscope.analysis.causal",
    "cross_play": "protocolscope.analysis.crossplay",
    "CausalInfluence": "protocolscope.analysis.causal",
    "MessageAblation": "protocolscope.analysis.causal",
    "causal_influence": "protocolscope.analysis.causal",
    "communication_report": "protocolscope.analysis.causal",
    "message_ablation": "protocolscope.analysis.causal",
    "SwitchTree": "protocolscope.analysis.switch_tree",
    "fit_switch_tree": "protocolscope.analysis.switch_tree",
    "play_switch_policy": "protocolscope.analysis.switch_tree",
    "switch_decisions": "protocolscope.analysis.switch_tree",
    "switch_features": "protocolscope.analysis.switch_tree",
    "three_prisoner_protocol": "protocolscope.analysis.switch_tree",
}


def __getattr__(name: str):
    if name in _PLAYING:
        return getattr(importlib.import_module(_PLAYING[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
