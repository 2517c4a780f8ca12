"""Message batch norm recalibration on the discrete channel (evaluate(recalibrate=True))."""

from pathlib import Path

import pytest
import torch

from protocolscope import evaluate, load_checkpoint
from protocolscope.algorithms import get_channel
from protocolscope.algorithms.rollout import rollout
from protocolscope.errors import ProtocolscopeError
from protocolscope.execution.evaluate import recalibrate_message_norm
from protocolscope.execution.play import Recorder
from protocolscope.model.dru import DRU

TRAINED = Path(__file__).resolve().parent.parent / "trained"


def test_recalibrated_statistics_are_those_of_the_discrete_channel():
    ckpt = load_checkpoint(TRAINED / "multistep_dial" / "checkpoint.pt")
    cfg, game, net = ckpt.config, ckpt.game, ckpt.net
    dru = DRU(cfg.sigma, cfg.threshold)
    before = net.msg_bn.running_mean.clone()
    calibrated = recalibrate_message_norm(net, game, cfg.method, dru, episodes=500, seed=3)
    assert torch.equal(net.msg_bn.running_mean, before)  # the original is untouched
    assert not calibrated.training and not calibrated.msg_bn.training
    # step 1's incoming messages of the same discrete rollout: their mean is the statistic
    with torch.inference_mode():
        recorder = Recorder(game)
        rollout(calibrated, game, 500, torch.Generator().manual_seed(3),
                channel=get_channel("dial", game.message_bits), dru=dru, split="train",
                observers=[recorder])
    received = recorder.records["received"][1].reshape(-1, game.message_bits)  # (B*n, bits)
    assert set(received.unique().tolist()) <= {0.0, 1.0}
    torch.testing.assert_close(calibrated.msg_bn.running_mean[1], received.mean(0),
                               rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(calibrated.msg_bn.running_var[1], received.var(0),
                               rtol=1e-4, atol=1e-6)


def test_recalibration_recovers_an_overencoding_protocol():
    """Multi-step sigma=0.5 seed 0 uses intermediate levels: its receivers normalise the
    discrete messages with training-channel statistics and lose ~0.1 of reward."""
    ckpt = load_checkpoint(TRAINED / "multistep_dial" / "checkpoint.pt")
    plain = evaluate(ckpt, episodes=1000, split="train")
    fixed = evaluate(ckpt, episodes=1000, split="train", recalibrate=True)
    assert fixed["recalibrated"] and not plain["recalibrated"]
    assert fixed["normalised_reward"] > plain["normalised_reward"] + 0.05


def test_recalibration_leaves_rial_alone():
    ckpt = load_checkpoint(TRAINED / "parity_rial" / "checkpoint.pt")
    a = evaluate(ckpt, episodes=300)
    b = evaluate(ckpt, episodes=300, recalibrate=True)
    assert a["mean_reward"] == b["mean_reward"]


def test_recalibrate_needs_the_discrete_channel():
    ckpt = load_checkpoint(TRAINED / "parity_dial" / "checkpoint.pt")
    with pytest.raises(ProtocolscopeError, match="discrete"):
        evaluate(ckpt, episodes=10, channel="training", recalibrate=True)
