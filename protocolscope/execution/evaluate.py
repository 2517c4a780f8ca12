"""Greedy evaluation with the discretised channel, as in decentralised execution."""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from protocolscope.algorithms import get_channel
from protocolscope.algorithms.rollout import Trace
from protocolscope.errors import require
from protocolscope.execution.play import check_rollout_request, play
from protocolscope.execution.policy import Policy
from protocolscope.games import Game
from protocolscope.model.cnet import CNet
from protocolscope.model.device import network_on
from protocolscope.model.dru import DRU

if TYPE_CHECKING:
    from protocolscope.runs.checkpoint import Checkpoint


#: the channels an evaluation plays DIAL's messages through: thresholded, the noisy
#: training channel, or the noiseless training channel (the original's first release)
EVAL_CHANNELS = ("discrete", "training", "continuous")


def _execution_dru(dru: DRU, channel: str | None) -> tuple[DRU, str]:
    """The DRU an evaluation plays and the name of its channel: ``None`` keeps the
    DRU's own execution channel (a run's ``test_channel``)."""
    if channel is None:
        return dru, dru.execution
    if channel != "training" and channel != dru.execution:
        return dru.with_execution(channel), channel
    return dru, channel


def _greedy_rollout(net: CNet, game: Game, method: str, dru: DRU, episodes: int,
                    seed: int | Sequence[int], split: str, noisy_channel: bool) -> Trace:
    """One batch of ``episodes`` greedy episodes (:func:`protocolscope.execution.play.play`) in the
    network's own mode; a sequence of seeds plays ``episodes`` per member of a
    population network."""
    return play(Policy(net, game, method, dru), episodes, seed, split=split,
                noisy_channel=noisy_channel, eval_mode=False)


def _reward_record(mean: float, game: Game, episodes: int, seed: int, split: str,
                   channel: str) -> dict[str, Any]:
    oracle = game.oracle_reward()
    return {"mean_reward": mean, "normalised_reward": mean / oracle, "oracle_reward": oracle,
            "episodes": episodes, "seed": seed, "split": split, "channel": channel}


def evaluate_network(
    net: CNet,
    game: Game,
    method: str,
    dru: DRU,
    episodes: int = 1000,
    seed: int = 0,
    split: str = "test",
    channel: str | None = None,
) -> dict[str, float]:
    """Mean and oracle-normalised reward of greedy play (epsilon = 0).

    ``channel="discrete"`` thresholds DIAL messages (execution); ``"training"`` uses
    the noisy DRU of training instead; ``"continuous"`` the noiseless training channel
    (the original's first release, whose test messages were never discretised);
    ``None`` the DRU's own execution channel.  Batch norm uses its running statistics.
    """
    check_rollout_request(episodes, channel or dru.execution, EVAL_CHANNELS)
    dru, channel = _execution_dru(dru, channel)
    was_training = net.training
    net.eval()
    try:
        trace = _greedy_rollout(net, game, method, dru, episodes, seed, split,
                                noisy_channel=channel == "training")
        mean = float(trace.episode_reward.mean())
    finally:
        net.train(was_training)
    return _reward_record(mean, game, episodes, seed, split, channel)


def recalibrate_message_norm(
    net: CNet,
    game: Game,
    method: str,
    dru: DRU,
    episodes: int = 1000,
    seed: int = 0,
    split: str = "train",
) -> CNet:
    """A copy of ``net`` whose message batch norm statistics describe the discrete channel.

    The running statistics of the message batch norm are averages over training, where
    DIAL's receivers get ``Logistic(m + noise)``; at execution they get ``1{m > 0}``.
    When a protocol uses intermediate message levels the two distributions differ, and
    the receivers normalise the discrete messages with the wrong mean and variance.
    This re-estimates each step's statistics from one greedy rollout of ``episodes``
    episodes through the discretised channel (the batch statistics of that rollout),
    leaving every weight as it is.  Only DIAL has a channel that changes at execution;
    for RIAL and NoComm the copy is unchanged.  See docs/learners.md for the measured
    effect.
    """
    check_rollout_request(episodes, "discrete")
    require(net.spec.bn_eval == "running",
            "recalibrate re-estimates running statistics, which bn_eval='batch' never uses")
    calibrated = copy.deepcopy(net).eval()
    if not get_channel(method, game.message_bits).changes_at_execution:
        return calibrated
    norm = calibrated.msg_bn
    norm.train()  # batch statistics, and running statistics := those (momentum 1)
    norm.momentum = 1.0
    _greedy_rollout(calibrated, game, method, dru, episodes, seed, split, noisy_channel=False)
    norm.momentum = net.msg_bn.momentum
    return calibrated.eval()


def evaluate(
    checkpoint: Checkpoint,
    episodes: int = 1000,
    seed: int = 0,
    split: str = "test",
    channel: str | None = None,
    recalibrate: bool = False,
    bn_eval: str | None = None,
    device: str = "cpu",
) -> dict[str, Any]:
    """Evaluate a loaded checkpoint (see :func:`protocolscope.load_checkpoint`).

    ``device`` ("cpu", "cuda") runs the evaluation there, on a copy of the network.

    ``channel`` (:func:`evaluate_network`) defaults to the checkpoint's
    ``test_channel``: "discrete" unless it was trained to be tested on "continuous".

    ``bn_eval`` ("running" or "batch") overrides the checkpoint's batch norm
    statistics at evaluation (``TrainConfig.bn_eval``) for this call only.

    ``recalibrate=True`` first re-estimates the message batch norm statistics on the
    discrete channel (:func:`recalibrate_message_norm`, ``episodes`` episodes of the
    training split, seed ``seed + 1``); it applies to ``channel="discrete"`` only.
    """
    cfg = checkpoint.config
    channel = cfg.test_channel if channel is None else channel
    check_rollout_request(episodes, channel, EVAL_CHANNELS)
    dru = cfg.make_dru(None if channel == "training" else channel)
    require(isinstance(recalibrate, bool), f"recalibrate must be True or False, got "
            f"{recalibrate!r}")
    require(not (recalibrate and channel != "discrete"),
            "recalibrate re-estimates the statistics of the discrete channel: use it with "
            "channel='discrete'")
    net = checkpoint.net
    net, _ = network_on(net, device)
    if bn_eval is not None and bn_eval != net.spec.bn_eval:
        net = copy.deepcopy(net).set_bn_eval(bn_eval)
    if recalibrate:
        net = recalibrate_message_norm(net, checkpoint.game, cfg.method, dru,
                                       episodes=episodes, seed=seed + 1)
    result: dict[str, Any] = evaluate_network(
        net, checkpoint.game, cfg.method, dru,
        episodes=episodes, seed=seed, split=split, channel=channel,
    )
    result["epoch"] = checkpoint.epoch
    result["recalibrated"] = recalibrate
    result["bn_eval"] = net.spec.bn_eval
    return result
