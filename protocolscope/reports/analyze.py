"""One call that opens a checkpoint's protocol up: ``protocolscope analyze``.

:func:`analyze_checkpoint` samples greedy episodes, extracts the protocol the way
that suits the game, and writes into ``out_dir``:

* ``episodes.npz``: the sampled :class:`~protocolscope.episodes.Episodes`;
* ``protocol.txt``: the protocol as text: the game's own view where it has one
  (:func:`protocol_views`: the switch decision tree; the MNIST code tables and the
  colour-digit verdict), else ``P(message | meaning)`` of the heard messages (the
  parity game, a registered game);
* ``*.png``: the figures (tree or code heatmap, message activations, the DRU
  channel at the run's sigma);
* ``metrics.json``: evaluation, protocol fidelity or decoding accuracy, mutual
  information with its shuffled baseline, bimodality, causal influence and ablations.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from protocolscope.algorithms import get_channel
from protocolscope.analysis.readable import plain
from protocolscope.episodes import Episodes
from protocolscope.errors import ProtocolscopeError, require
from protocolscope.execution.evaluate import evaluate
from protocolscope.execution.play import sample_episodes
from protocolscope.model.device import resolve
from protocolscope.runs.checkpoint import Checkpoint
from protocolscope.runs.storage import atomic_save_figure, atomic_write_text


def _save(fig: Any, path: Path) -> str:
    atomic_save_figure(fig, path, dpi=120, bbox_inches="tight")
    return path.name


def protocol_views() -> dict[str, Callable[[Episodes], tuple[list[str], dict, dict]]]:
    """The paper-specific protocol views, by game: the switch tree, the MNIST code tables."""
    from protocolscope.analysis import codes, switch_tree

    return {**switch_tree.PROTOCOL_VIEWS, **codes.PROTOCOL_VIEWS}


def message_table_view(episodes: Episodes, feature: str) -> tuple[list[str], dict, dict]:
    """The view of a game without its own: ``P(message | feature)`` of the heard messages,
    every sender pooled (:func:`~protocolscope.analysis.message_table.message_table`)."""
    from protocolscope.analysis.message_table import message_table

    tab = message_table(episodes, feature, unit="auto")
    width = max(len(w) for w in tab.words)
    lines = [f"P(message | {feature}) of the heard messages, all senders:",
             f"{feature:>8}  " + "  ".join(f"{w:>{width}}" for w in tab.words) + "      n"]
    for value, row, count in zip(tab.values, tab.probabilities, tab.counts.sum(axis=1),
                                 strict=True):
        lines.append(f"{value:>8}  " + "  ".join(f"{p:>{width}.2f}" for p in row)
                     + f"  {int(count):5d}")
    metrics = {"message_table": {"feature": feature, "values": list(tab.values),
                                 "messages": list(tab.words), "counts": tab.counts.tolist()}}
    return lines, metrics, {"messages.png": tab.plot()}


def protocol_summary(episodes: Episodes) -> tuple[str, dict[str, Any], dict[str, Any]]:
    """(text, metrics, figures) describing the protocol in ``episodes``: the game's own view
    (:func:`protocol_views`) or the message table of its meaning, and the message-state
    information."""
    from protocolscope.analysis.information import message_state_information
    from protocolscope.analysis.metrics import heard_mask

    if not heard_mask(episodes, refuse_none=False).any():  # an early checkpoint: nothing heard
        return ("No message is heard in these episodes: the agents do not communicate (yet), "
                "so there is no protocol to describe.\n", {"mutual_information": None}, {})
    info = message_state_information(episodes)
    metrics: dict[str, Any] = {"mutual_information": {
        "state": info.state, "bits": info.mi_bits, "baseline_mean_bits": info.baseline_mean_bits,
        "baseline_std_bits": info.baseline_std_bits, "state_entropy_bits": info.state_entropy_bits,
    }}
    view = protocol_views().get(episodes.game)
    lines, extra, figures = (view(episodes) if view is not None
                             else message_table_view(episodes, info.state))
    metrics.update(extra)
    lines.append(f"Mutual information message ~ {info.state}: {info.mi_bits:.3f} bits "
                 f"(shuffled baseline {info.baseline_mean_bits:.3f} +- "
                 f"{info.baseline_std_bits:.3f}; state entropy {info.state_entropy_bits:.3f})")
    return "\n".join(lines) + "\n", metrics, figures


def analyze_checkpoint(
    checkpoint: Checkpoint, out_dir: str | Path, n_episodes: int = 1000, seed: int = 0,
    causal: bool = True, device: str = "cpu",
) -> dict[str, Any]:
    """Write the protocol, figures and metrics of ``checkpoint`` to ``out_dir``; the
    rollouts (sampling, interventions) run on ``device``."""
    from protocolscope.analysis.activations import (
        activation_histogram,
        activation_separation,
        bimodality,
        plot_activation_histograms,
    )
    from protocolscope.analysis.channel import plot_dru_density
    from protocolscope.analysis.metrics import protocol_metrics

    resolve(device)  # a missing CUDA device: before the output directory is made
    require(isinstance(n_episodes, int) and not isinstance(n_episodes, bool) and n_episodes > 0,
            f"episodes must be a positive integer, got {n_episodes!r}")  # and this
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ProtocolscopeError(f"cannot create output directory {out}: {err.strerror}") from None
    cfg = checkpoint.config
    method = get_channel(cfg.method, checkpoint.game.message_bits)
    episodes = sample_episodes(checkpoint, n_episodes=n_episodes, seed=seed, device=device)
    episodes.save(out / "episodes.npz")
    text, metrics, figures = protocol_summary(episodes)
    found = protocol_metrics(episodes, n_shuffles=20, seed=seed)
    metrics["protocol_metrics"] = found.to_dict()
    text += "\nThe literature's metrics, each beside its shuffled baseline:\n" + str(found) + "\n"
    metrics["evaluation"] = evaluate(checkpoint, episodes=n_episodes, seed=seed)
    metrics["checkpoint"] = {"path": str(checkpoint.path), "epoch": checkpoint.epoch,
                             "config": cfg.to_dict(), **checkpoint.meta}
    if method.changes_at_execution and metrics["mutual_information"] is not None:  # heard ones
        hist = activation_histogram(episodes)
        metrics["activations"] = {"bimodality": bimodality(hist.values),
                                  "n": int(len(hist.values))}
        figures["activations.png"] = plot_activation_histograms(
            {f"{cfg.game} DIAL sigma={cfg.sigma:g}": episodes})
        state = metrics["mutual_information"]["state"]
        meaning = episodes.features.get(state)
        if meaning is not None and meaning.ndim == 3 and np.issubdtype(meaning.dtype,
                                                                       np.integer):
            sep = activation_separation(episodes, state)
            metrics["activations"]["separation"] = sep.to_dict()
            text += (f"\nThe activations before the channel by {state} (training noise sigma "
                     f"{cfg.sigma:g}):\n{sep}\n")
        if cfg.sigma > 0:
            figures["channel.png"] = plot_dru_density(sigmas=(cfg.sigma,))
    if causal and method.listens:
        from protocolscope.analysis.causal import communication_report

        metrics["communication"] = communication_report(checkpoint, n_episodes, seed, device)
    written = [_save(fig, out / name) for name, fig in figures.items()]
    header = (f"{cfg.game} / {cfg.method}{'' if cfg.share_parameters else '-NS'}, epoch "
              f"{checkpoint.epoch}: test normalised reward "
              f"{metrics['evaluation']['normalised_reward']:.3f} over {n_episodes} episodes\n\n")
    atomic_write_text(out / "protocol.txt", header + text)
    metrics["files"] = ["episodes.npz", "protocol.txt", "metrics.json", *written]
    atomic_write_text(out / "metrics.json", json.dumps(plain(metrics), indent=2) + "\n")
    return plain(metrics)
