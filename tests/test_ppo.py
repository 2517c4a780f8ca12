"""Recurrent PPO (protocolscope.algorithms.ppo): by hand, and on the games."""

from __future__ import annotations

import math

import pytest
import torch

import protocolscope as ps
from protocolscope.algorithms import METHODS, get_channel
from protocolscope.algorithms.pg import standardised
from protocolscope.algorithms.ppo import PPO, Collect, _NoisyChannel, clipped_objective, gae
from protocolscope.algorithms.rollout import rollout
from protocolscope.errors import ProtocolscopeError
from protocolscope.model.device import generator
from protocolscope.training.learner import Learner


def test_the_ppo_methods_are_registered_with_their_channels():
    assert METHODS[-3:] == ("ppo", "ppo-words", "ppo-nocomm")
    assert get_channel("ppo", 2).gradient_crosses and get_channel("ppo", 2).message_outputs == 2
    assert get_channel("ppo-words", 2).per_word and get_channel("ppo-words", 2).message_outputs == 4
    assert not get_channel("ppo-nocomm", 2).listens


def test_the_clipped_objective_by_hand():
    ratio = torch.tensor([0.5, 0.9, 1.1, 1.5, 0.5, 1.5])
    adv = torch.tensor([1.0, 1.0, 1.0, 1.0, -1.0, -1.0])
    # A > 0: min(rho, clip(rho)) A -> 0.5, 0.9, 1.1, 1.2; A < 0: -max(rho, clip) -> -0.8, -1.5
    expected = [0.5, 0.9, 1.1, 1.2, -0.8, -1.5]
    assert clipped_objective(ratio, adv, 0.2).tolist() == pytest.approx(expected)


def test_gae_on_three_steps_by_hand():
    """One agent, three steps, the episode ends at the last: with gamma 0.9, lambda 0.5,
    deltas d2 = r2 - V2, d1 = r1 + g V2 - V1, d0 = r0 + g V1 - V0; A2 = d2,
    A1 = d1 + g l A2, A0 = d0 + g l A1; R = A + V."""
    r = torch.tensor([[1.0], [0.0], [2.0]])
    v = torch.tensor([[[0.5]], [[1.0]], [[1.5]]])
    terminal = torch.tensor([[False], [False], [True]])
    alive = torch.ones(3, 1, dtype=torch.bool)
    g, lam = 0.9, 0.5
    d2 = 2.0 - 1.5
    d1 = 0.0 + g * 1.5 - 1.0
    d0 = 1.0 + g * 1.0 - 0.5
    a2 = d2
    a1 = d1 + g * lam * a2
    a0 = d0 + g * lam * a1
    adv, ret = gae(r, v, terminal, alive, g, lam)
    assert adv[:, 0, 0].tolist() == pytest.approx([a0, a1, a2])
    assert ret[:, 0, 0].tolist() == pytest.approx([a0 + 0.5, a1 + 1.0, a2 + 1.5])


def test_gae_stops_at_the_end_and_masks_the_steps_after_it():
    r = torch.tensor([[1.0], [0.0], [0.0]])
    v = torch.tensor([[[0.25]], [[9.0]], [[9.0]]])
    terminal = torch.tensor([[True], [False], [False]])
    alive = torch.tensor([[True], [False], [False]])
    adv, ret = gae(r, v, terminal, alive, 1.0, 1.0)
    assert adv[:, 0, 0].tolist() == pytest.approx([0.75, 0.0, 0.0])  # no bootstrap on V1
    assert ret[:, 0, 0].tolist() == pytest.approx([1.0, 0.0, 0.0])


def test_advantages_are_standardised_per_member_over_alive_steps():
    adv = torch.tensor([[[1.0], [2.0], [10.0], [30.0]], [[3.0], [99.0], [20.0], [40.0]]])
    alive = torch.tensor([[True, True, True, True], [True, False, True, True]])
    out = standardised(adv, alive, members=2)
    first = torch.tensor([1.0, 2.0, 3.0])
    z = (first - first.mean()) / first.std(unbiased=False)
    assert [out[0, 0, 0], out[0, 1, 0], out[1, 0, 0]] == pytest.approx(z.tolist(), abs=1e-5)
    second = torch.tensor([10.0, 30.0, 20.0, 40.0])
    z2 = (second - second.mean()) / second.std(unbiased=False)
    assert [out[0, 2, 0], out[0, 3, 0], out[1, 2, 0], out[1, 3, 0]] == pytest.approx(
        z2.tolist(), abs=1e-5)


def _lewis(method, **kw):
    return ps.TrainConfig(game="lewis", method=method, hidden=16, batch_size=8, **kw)


def test_the_listeners_losses_reach_the_speaker_through_the_dru():
    """Lewis: the speaker's message head has no loss of its own under ppo (DIAL's channel),
    so its gradient is the listener's, through the channel: nonzero; detached, zero."""
    cfg = _lewis("ppo")
    learner = Learner(cfg, cfg.make_game())
    algo: PPO = learner.algorithm
    gens = generator(0)
    channel = _NoisyChannel(algo.channel(2, cfg))
    collect = Collect(record_states=True)
    with torch.no_grad():
        trace = rollout(learner.net, learner.game, 8, gens, channel=channel, dru=learner.dru,
                        act=lambda q, m: torch.zeros(q.shape[:2], dtype=torch.long)
                        + (q.shape[-1] - 1) * 0, noisy_channel=True, observers=[collect])
    ep = collect.episodes
    ep.noise = channel.noise
    adv, ret = gae(trace.rewards, torch.stack(ep.values), trace.terminal, trace.alive, 1, 0.95)
    rows = torch.arange(8)
    n_act = learner.game.n_actions

    def message_grad(detach: bool) -> torch.Tensor:
        learner.net.zero_grad()
        dru = learner.dru
        noisy = dru.noisy
        if detach:
            dru.noisy = lambda m, noise: noisy(m.detach(), noise)
        try:
            algo.minibatch_loss(learner, trace, ep, rows, adv, ret,
                                torch.stack(ep.log_prob)).sum().backward()
        finally:
            dru.noisy = noisy
        return learner.net.out_fc2.weight.grad[..., n_act:n_act + 2].clone()

    assert message_grad(False).abs().sum() > 0
    assert message_grad(True).abs().sum() == 0


def test_the_first_minibatch_step_starts_at_ratio_one():
    """Replaying the collection with the same weights gives its log-probabilities back
    (one minibatch, the batch norms' statistics as in the collection)."""
    for method in ("ppo", "ppo-words", "ppo-nocomm"):
        cfg = ps.TrainConfig(game="switch", method=method, hidden=16, batch_size=8)
        learner = Learner(cfg, cfg.make_game())
        algo = learner.algorithm
        channel = _NoisyChannel(algo.channel(1, cfg))
        collect = Collect(record_states=channel.gradient_crosses)
        gens = generator(1)
        with torch.no_grad():
            trace = rollout(learner.net, learner.game, 8, gens, channel=channel,
                            dru=learner.dru, act=None, noisy_channel=True, observers=[collect])
            ep = collect.episodes
            ep.noise = channel.noise
            log_prob, _, values = algo.replay(learner, trace, ep, torch.arange(8))
        torch.testing.assert_close(log_prob, torch.stack(ep.log_prob), atol=1e-5, rtol=0)
        torch.testing.assert_close(values, torch.stack(ep.values), atol=1e-5, rtol=0)


@pytest.mark.parametrize("method", ["ppo", "ppo-words"])
def test_ppo_solves_a_lewis_game(method):
    """Two objects, one bit: measured (seed 0), both at 1.0 from the first evaluation
    (epoch 30).  The default game (4 objects, 2 bits): ppo-words at 1.0 by epoch 60, ppo
    by epoch 420 (docs/beyond_the_paper.md, learning rules)."""
    result = ps.train(ps.TrainConfig(game="lewis", method=method, epochs=60, eval_every=60,
                                     eval_episodes=200, valid_episodes=0,
                                     game_params={"n_objects": 2}, message_bits=1), quiet=True)
    assert result.final["test_normalised"] >= 0.9


def test_a_ppo_population_member_is_its_single_run_and_resumes(tmp_path):
    cfg = ps.TrainConfig(game="switch", method="ppo-words", hidden=16, batch_size=8, epochs=6,
                         eval_every=3, eval_episodes=20, valid_episodes=0)
    pop = ps.train_population(cfg, [0, 1], quiet=True)
    single = ps.train(ps.TrainConfig(**{**cfg.to_dict(), "seed": 1}), quiet=True)
    assert pop[1].history[-1]["loss"] == pytest.approx(single.history[-1]["loss"], rel=1e-5)
    # resume: 3 epochs, then 3 more, is the run of 6
    half = ps.TrainConfig(**{**cfg.to_dict(), "epochs": 3})
    ps.train(half, tmp_path / "r", quiet=True)
    resumed = ps.train(cfg, tmp_path / "r", resume=True, quiet=True)
    whole = ps.train(cfg, quiet=True)
    assert resumed.history[-1]["loss"] == pytest.approx(whole.history[-1]["loss"], rel=1e-6)
    assert resumed.history[-1]["test_reward"] == whole.history[-1]["test_reward"]


def test_ppo_refuses_bad_settings():
    for kw, message in (({"ppo_minibatches": 64}, "must be at most batch_size"),
                        ({"ppo_clip": 1.5}, "ppo_clip must be in"),
                        ({"gae_lambda": -0.1}, "gae_lambda must be in"),
                        ({"ppo_epochs": 0}, "ppo_epochs must be a positive integer")):
        with pytest.raises(ProtocolscopeError, match=message):
            ps.TrainConfig(game="switch", method="ppo", **kw).validate()


def test_the_textbook_estimator_stays_available():
    cfg = ps.TrainConfig(game="lewis", method="pg", advantage_norm=False)
    cfg.validate()
    assert not math.isnan(cfg.lr)


def test_the_central_critic_sees_every_agent_and_trains(tmp_path):
    """MAPPO: one value per episode step, the same for every agent, a function of every
    agent's features; a run trains, resumes and evaluates (decentralised)."""
    cfg = ps.TrainConfig(game="lewis", method="ppo-words", critic="central", hidden=16,
                         batch_size=8, epochs=4, eval_every=2, eval_episodes=20,
                         valid_episodes=0)
    learner = Learner(cfg, cfg.make_game())
    net = learner.net
    assert net.spec.central_critic and net.spec.extra_outputs == 32
    features = torch.randn(5, 2, 32)
    value = learner.algorithm.value_of(net)(features)
    assert value.shape == (5, 2) and torch.equal(value[:, 0], value[:, 1])
    moved = features.clone()
    moved[:, 1] += 1.0  # the other agent's features move the first agent's value
    assert not torch.allclose(learner.algorithm.value_of(net)(moved)[:, 0], value[:, 0])
    half = ps.TrainConfig(**{**cfg.to_dict(), "epochs": 2})
    ps.train(half, tmp_path / "r", quiet=True)
    resumed = ps.train(cfg, tmp_path / "r", resume=True, quiet=True)
    whole = ps.train(cfg, quiet=True)
    assert resumed.history[-1]["loss"] == pytest.approx(whole.history[-1]["loss"], rel=1e-6)
    ckpt = ps.load_checkpoint(tmp_path / "r" / "checkpoint.pt")
    assert ps.evaluate(ckpt, episodes=20)["episodes"] == 20
    with pytest.raises(ProtocolscopeError, match="critic 'central' is the PPO methods'"):
        ps.TrainConfig(game="lewis", method="dial", critic="central").validate()
