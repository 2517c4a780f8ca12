"""Numbers of the shipped checkpoints that the play loop must keep bit-identical.

Run from a checkout's root (``python tests/play_reference.py OUT.json [--full]``) on two
revisions and compare the JSON files; tests/test_play.py recomputes the small set
and compares it, within float rounding, with tests/data/play_reference.json (computed on
main at 12dc2d8, before
the one play loop); tests/data/play_reference_full.json is the full set from the same
revision (14 shipped runs, 256 episodes each).  Floats are written with ``repr`` (exact).
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np

import protocolscope
from protocolscope.analysis.causal import causal_influence, communication_report

ROOT = Path(__file__).resolve().parent.parent
TRAINED = ROOT / "trained"
#: (run, episodes): the small set (the test) and the full set (the script with --full)
SMALL = (("switch3_dial", 64), ("parity_rial", 64), ("multistep_dial", 64), ("lewis8_pg", 64))
FULL = SMALL + (("switch3_rial", 256), ("switch4_dial", 256), ("multistep_rial", 256),
                ("colourdigit_dial", 256), ("colourdigit_rial", 256), ("parity_dial", 256),
                ("lewis_dial", 256), ("lewis8_gumbel", 256), ("mpe_sl_dial", 256),
                ("switch3_nocomm", 256))


def _digest(x: np.ndarray) -> str | list:
    """Discrete arrays: a hash of their bytes.  Float arrays: shape, sum and absolute sum,
    since another CPU's kernels round differently in the last bits (tests/test_play.py
    compares those with a tolerance; this script, run twice on one machine, exactly)."""
    x = np.ascontiguousarray(x)
    if np.issubdtype(x.dtype, np.floating):
        return [list(x.shape), float(x.astype(np.float64).sum()),
                float(np.abs(x.astype(np.float64)).sum())]
    head = f"{x.dtype}{x.shape}".encode()
    return hashlib.sha256(head + x.tobytes()).hexdigest()[:16]


def _random_policy_reward():
    try:
        from protocolscope.execution.play import random_policy_reward
    except ImportError:
        from protocolscope.games.base import random_policy_reward
    return random_policy_reward


def run_numbers(name: str, episodes: int) -> dict:
    ckpt = protocolscope.load_checkpoint(TRAINED / name / "checkpoint.pt")
    out: dict = {}
    out["evaluate"] = protocolscope.evaluate(ckpt, episodes=episodes, seed=3)["mean_reward"]
    out["evaluate_training"] = protocolscope.evaluate(
        ckpt, episodes=episodes, seed=3, channel="training")["mean_reward"]
    if ckpt.game.message_bits <= 8:
        report = communication_report(ckpt, n_episodes=episodes, seed=1)
        out["cic"] = report["cic"]
        out["cic_greedy"] = report["cic_greedy"]
        out["ablations"] = report["ablations"]
        out["intact"] = report["intact"]
        out["cic_softmax_t05"] = causal_influence(ckpt, n_episodes=episodes, seed=2,
                                                  temperature=0.5).cic_bits
    ep = protocolscope.sample_episodes(ckpt, n_episodes=episodes, seed=4)
    arrays = {k: _digest(getattr(ep, k)) for k in
              ("actions", "messages", "messages_raw", "received", "q_values", "rewards",
               "alive", "received_from")}
    arrays.update({f"feature:{k}": _digest(v) for k, v in sorted(ep.features.items())})
    arrays.update({f"state:{k}": _digest(v) for k, v in sorted(ep.state.items())})
    out["sample"] = arrays
    out["sample_meta"] = {k: ep.meta[k] for k in ("feature_specs", "hidden_features",
                                                  "oracle_reward") if k in ep.meta}
    out["sample_training"] = _digest(protocolscope.sample_episodes(
        ckpt, n_episodes=episodes, seed=4, channel="training").messages_raw)
    if ckpt.config.game == "switch":
        from protocolscope.analysis import fit_switch_tree

        tree = fit_switch_tree(ep)
        out["switch_tree"] = {"fidelity": tree.fidelity, "train_fidelity": tree.train_fidelity,
                              "text": tree.text, "class_counts": tree.class_counts}
    return out


def numbers(full: bool = False) -> dict:
    from protocolscope.analysis.switch_tree import (
        fit_switch_tree,
        play_switch_policy,
        three_prisoner_protocol,
    )
    from protocolscope.games import make_game

    out: dict = {"runs": {name: run_numbers(name, n) for name, n in (FULL if full else SMALL)}}
    scripted = play_switch_policy(three_prisoner_protocol, n_agents=3, n_episodes=200, seed=5)
    tree = fit_switch_tree(scripted)
    out["scripted_switch"] = {
        "reward": float(scripted.episode_reward.mean()),
        "arrays": {k: _digest(getattr(scripted, k)) for k in
                   ("actions", "messages", "messages_raw", "received", "rewards", "alive")},
        "features": {k: _digest(v) for k, v in sorted(scripted.features.items())},
        "received_from": _digest(scripted.received_from),
        "tree": {"fidelity": tree.fidelity, "text": tree.text}}
    rpr = _random_policy_reward()
    out["random_policy_reward"] = {g: rpr(make_game(g), 500, 7) for g in
                                   ("switch", "parity", "multi-step", "lewis")}
    return out


if __name__ == "__main__":
    text = json.dumps(numbers("--full" in sys.argv), indent=1, sort_keys=True)
    Path(sys.argv[1]).write_text(text + "\n")
