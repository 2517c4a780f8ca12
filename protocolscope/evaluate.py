"""Greedy evaluation with the discretised channel, as in decentralised execution."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

from protocolscope.cnet import CNet
from protocolscope.dru import DRU
from protocolscope.errors import require
from protocolscope.games import Game
from protocolscope.rollout import rollout

if TYPE_CHECKING:
    from protocolscope.checkpoint import Checkpoint


def check_rollout_request(episodes: int, channel: str) -> None:
    """Validate the episode count and channel of an evaluation or sampling request."""
    require(isinstance(episodes, int) and episodes > 0,
            f"episodes must be a positive integer, got {episodes!r}")
    require(channel in ("discrete", "training"),
            f"channel must be 'discrete' or 'training', got {channel!r}")


def evaluate_network(
    net: CNet,
    game: Game,
    method: str,
    dru: DRU,
    episodes: int = 1000,
    seed: int = 0,
    split: str = "test",
    channel: str = "discrete",
) -> dict[str, float]:
    """Mean and oracle-normalised reward of greedy play (epsilon = 0).

    ``channel="discrete"`` thresholds DIAL messages (execution); ``"training"`` uses
    the noisy DRU of training instead.  Batch norm uses its running statistics.
    """
    check_rollout_request(episodes, channel)
    was_training = net.training
    net.eval()
    try:
        with torch.inference_mode():
            gen = torch.Generator().manual_seed(seed)
            trace = rollout(net, game, episodes, gen, method=method, dru=dru, epsilon=0.0,
                            noisy_channel=channel == "training", split=split)
            mean = float(trace.episode_reward.mean())
    finally:
        net.train(was_training)
    oracle = game.oracle_reward()
    return {"mean_reward": mean, "normalised_reward": mean / oracle, "oracle_reward": oracle,
            "episodes": episodes, "seed": seed, "split": split, "channel": channel}


def evaluate(
    checkpoint: Checkpoint,
    episodes: int = 1000,
    seed: int = 0,
    split: str = "test",
    channel: str = "discrete",
) -> dict[str, Any]:
    """Evaluate a loaded checkpoint (see :func:`protocolscope.load_checkpoint`)."""
    cfg = checkpoint.config
    result: dict[str, Any] = evaluate_network(
        checkpoint.net, checkpoint.game, cfg.method, DRU(cfg.sigma, cfg.threshold),
        episodes=episodes, seed=seed, split=split, channel=channel,
    )
    result["epoch"] = checkpoint.epoch
    return result
