"""Chosen protocol metrics recorded as training goes (``--track-metrics NAMES``).

At every evaluation :func:`protocolscope.training.loop.train` hands each run's network to a
:class:`MetricTracker`, which plays ``episodes`` greedy held-out episodes with it (the
evaluation's seed), measures the named metrics of the registry
(:data:`protocolscope.analysis.metrics.METRICS`) on that record and gives each result's
value and its shuffled baseline's mean (``KEY``, ``KEY:baseline``); training writes them
into that evaluation's row of ``RUN/metrics.csv``, in columns after the fixed ones
(docs/rundir.md), so they resume, plot and read like the learning curve.
"""

from __future__ import annotations

import math
from typing import Any

from protocolscope.analysis.metrics import METRICS, protocol_metrics
from protocolscope.errors import require
from protocolscope.execution.policy import Policy


def parse_names(text: str) -> tuple[str, ...]:
    """``"a,b"`` -> ``("a", "b")``, each a registered metric (one line otherwise)."""
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    unknown = [n for n in names if n not in METRICS]
    require(not unknown, f"--track-metrics: unknown metric {', '.join(map(repr, unknown))}; "
                         f"choose from {', '.join(METRICS)}")
    return names


class MetricTracker:
    """Measures ``names`` on ``episodes`` greedy episodes of a network (module docstring)."""

    def __init__(self, names: tuple[str, ...], episodes: int = 200, n_shuffles: int = 5):
        require(isinstance(episodes, int) and episodes > 0,
                f"--track-episodes must be a positive integer, got {episodes!r}")
        self.names, self.episodes, self.n_shuffles = names, episodes, n_shuffles

    def measure(self, config: Any, net: Any, game: Any, seed: int) -> dict[str, float]:
        """Each metric's value and baseline mean (``KEY`` and ``KEY:baseline``); NaN where
        it does not apply."""
        from protocolscope.execution.play import play, record_episodes

        policy = Policy(actor=net, game=game, method=config.method,
                        dru=config.make_dru("discrete"), name="training")
        was_training = net.training
        try:
            record = record_episodes(policy, play(policy, self.episodes, seed=seed,
                                                  record=True), config.game, {"seed": seed})
        finally:
            net.train(was_training)
        found = protocol_metrics(record, n_shuffles=self.n_shuffles, seed=seed,
                                 metrics=self.names)
        row = {key: math.nan for key in found.skipped}
        for key, result in found.results.items():
            row[key] = result.value
            row[f"{key}:baseline"] = result.baseline_mean
        return row


#: reading a run directory is the reports' (:mod:`protocolscope.reports.runs`)
