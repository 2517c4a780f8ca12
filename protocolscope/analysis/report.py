"""One call that opens a checkpoint's protocol up: ``protocolscope analyze``.

:func:`analyze_checkpoint` samples greedy episodes, extracts the protocol the way
that suits the game, and writes into ``out_dir``:

* ``episodes.npz``: the sampled :class:`~protocolscope.episodes.Episodes`;
* ``protocol.txt``: the protocol as text (switch: the decision tree; MNIST games:
  the code table and its decoding accuracy; colour-digit: the parity/colour verdict;
  parity: what agent 1 sends for each bit);
* ``*.png``: the figures (tree or code heatmap, message activations, the DRU
  channel at the run's sigma);
* ``metrics.json``: evaluation, protocol fidelity or decoding accuracy, mutual
  information with its shuffled baseline, bimodality, causal influence and ablations.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from protocolscope.checkpoint import Checkpoint
from protocolscope.episodes import Episodes, sample_episodes
from protocolscope.errors import ProtocolscopeError
from protocolscope.evaluate import evaluate
from protocolscope.storage import atomic_save_figure, atomic_write_text


def _clean(value: Any) -> Any:
    """JSON-safe copy: numpy scalars to Python, NaN to None."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _save(fig: Any, path: Path) -> str:
    atomic_save_figure(fig, path, dpi=120, bbox_inches="tight")
    return path.name


def protocol_summary(episodes: Episodes) -> tuple[str, dict[str, Any], dict[str, Any]]:
    """(text, metrics, figures) describing the protocol in ``episodes``."""
    from protocolscope.analysis.codes import (
        colour_digit_protocol,
        colour_digit_value,
        digit_code_table,
    )
    from protocolscope.analysis.information import message_state_information
    from protocolscope.analysis.switch_tree import fit_switch_tree

    metrics: dict[str, Any] = {}
    figures: dict[str, Any] = {}
    lines: list[str] = []
    info = message_state_information(episodes)
    metrics["mutual_information"] = {
        "state": info.state, "bits": info.mi_bits, "baseline_mean_bits": info.baseline_mean_bits,
        "baseline_std_bits": info.baseline_std_bits, "state_entropy_bits": info.state_entropy_bits,
    }
    if episodes.game == "switch":
        tree = fit_switch_tree(episodes)
        lines += [f"Decision tree of the agent in the room (fidelity {tree.fidelity:.3f} "
                  f"on {tree.n_held_out} held-out decisions):", "", tree.text]
        metrics["tree"] = {"fidelity": tree.fidelity, "n_decisions": tree.n_decisions,
                           "depth": int(tree.tree.get_depth()),
                           "leaves": int(tree.tree.get_n_leaves())}
        figures["tree.png"] = tree.plot()
    elif episodes.game in ("multi-step", "colour-digit"):
        for agent in range(episodes.n_agents):
            code = digit_code_table(episodes, agent=agent)
            lines += [f"Agent {agent + 1}: P(bit = 1 | digit, step) "
                      f"(decoding accuracy {code.decoding_accuracy:.3f}, held-out "
                      f"{code.held_out_accuracy:.3f}, chance {code.chance:.3f})",
                      "digit  " + "  ".join(code.column_labels())]
            for digit, row in enumerate(code.table):
                lines.append(f"{digit:>5}  " + "  ".join(f"{p:4.2f}" for p in row))
            lines.append("")
            metrics[f"digit_code_agent{agent + 1}"] = {
                "decoding_accuracy": code.decoding_accuracy,
                "held_out_accuracy": code.held_out_accuracy, "chance": code.chance,
                "table": code.table.tolist()}
            figures[f"code_agent{agent + 1}.png"] = code.plot()
        if episodes.game == "colour-digit":
            protos = [colour_digit_protocol(episodes, agent=a) for a in (0, 1)]
            for proto in protos:
                lines.append(f"Colour-digit protocol of agent {proto.agent + 1}: {proto.verdict} "
                             f"(parity decoded {proto.parity_accuracy:.3f}, colour "
                             f"{proto.colour_accuracy:.3f})")
                metrics[f"colour_digit_protocol_agent{proto.agent + 1}"] = {
                    "verdict": proto.verdict, "parity_accuracy": proto.parity_accuracy,
                    "colour_accuracy": proto.colour_accuracy}
                figures[f"colour_digit_protocol_agent{proto.agent + 1}.png"] = proto.plot()
            value = colour_digit_value(protos[0].verdict, protos[1].verdict)
            lines.append(f"These two protocols are worth at most {value:.2f} of the oracle's "
                         "reward (1.00: both send their parity)")
            metrics["colour_digit_value"] = value
    elif episodes.game == "parity":
        sent = episodes.messages[:, 0, 0, 0]
        bit = episodes.state["bits"][:, 0]
        for b in (0, 1):
            p_one = float(sent[bit == b].mean()) if (bit == b).any() else float("nan")
            lines.append(f"agent 1 sees s1 = {b}: sends 1 with probability {p_one:.3f}")
    lines.append(f"Mutual information message ~ {info.state}: {info.mi_bits:.3f} bits "
                 f"(shuffled baseline {info.baseline_mean_bits:.3f} +- "
                 f"{info.baseline_std_bits:.3f}; state entropy {info.state_entropy_bits:.3f})")
    return "\n".join(lines) + "\n", metrics, figures


def analyze_checkpoint(
    checkpoint: Checkpoint, out_dir: str | Path, n_episodes: int = 1000, seed: int = 0,
    causal: bool = True,
) -> dict[str, Any]:
    """Write the protocol, figures and metrics of ``checkpoint`` to ``out_dir``."""
    from protocolscope.analysis.activations import (
        activation_histogram,
        bimodality,
        plot_activation_histograms,
    )
    from protocolscope.analysis.channel import plot_dru_density

    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ProtocolscopeError(f"cannot create output directory {out}: {err.strerror}") from None
    cfg = checkpoint.config
    episodes = sample_episodes(checkpoint, n_episodes=n_episodes, seed=seed)
    episodes.save(out / "episodes.npz")
    text, metrics, figures = protocol_summary(episodes)
    metrics["evaluation"] = evaluate(checkpoint, episodes=n_episodes, seed=seed)
    metrics["checkpoint"] = {"path": str(checkpoint.path), "epoch": checkpoint.epoch,
                             "config": cfg.to_dict(), **checkpoint.meta}
    if cfg.method == "dial":
        hist = activation_histogram(episodes)
        metrics["activations"] = {"bimodality": bimodality(hist.values),
                                  "n": int(len(hist.values))}
        figures["activations.png"] = plot_activation_histograms(
            {f"{cfg.game} DIAL sigma={cfg.sigma:g}": episodes})
        if cfg.sigma > 0:
            figures["channel.png"] = plot_dru_density(sigmas=(cfg.sigma,))
    if causal and cfg.method != "nocomm":
        from protocolscope.analysis.causal import communication_report

        metrics["communication"] = communication_report(checkpoint, n_episodes, seed)
    written = [_save(fig, out / name) for name, fig in figures.items()]
    header = (f"{cfg.game} / {cfg.method}{'' if cfg.share_parameters else '-NS'}, epoch "
              f"{checkpoint.epoch}: test normalised reward "
              f"{metrics['evaluation']['normalised_reward']:.3f} over {n_episodes} episodes\n\n")
    atomic_write_text(out / "protocol.txt", header + text)
    metrics["files"] = ["episodes.npz", "protocol.txt", "metrics.json", *written]
    atomic_write_text(out / "metrics.json", json.dumps(_clean(metrics), indent=2) + "\n")
    return _clean(metrics)
