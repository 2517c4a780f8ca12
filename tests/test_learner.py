"""The learners: gradient paths, NS weights, the TD target, target syncs, learning."""

import pytest
import torch
from conftest import td_trace

from protocolscope.algorithms import get_channel, index_to_bits
from protocolscope.algorithms.qlearning import QLearning, TargetStep, td_loss
from protocolscope.algorithms.rollout import rollout
from protocolscope.config import TrainConfig
from protocolscope.errors import ProtocolscopeError
from protocolscope.model.network import build_network
from protocolscope.training.learner import Learner
from protocolscope.training.loop import train


def _small(**kw):
    base = dict(game="parity", hidden=16, eval_every=50, eval_episodes=200)
    base.update(kw)
    return TrainConfig(**base)


def _sender_grad_from_receiver(method: str) -> float:
    """|grad| on agent 1's (group 0) weights from agent 2's step-2 Q alone (NS mode)."""
    torch.manual_seed(0)
    cfg = _small(method=method, share_parameters=False)
    game = cfg.make_game()
    learner = Learner(cfg, game)
    learner.net.train()
    channel = get_channel(method, game.message_bits)
    target = TargetStep(learner.target, channel, False, message_q=method == "rial")
    trace = rollout(learner.net, game, 64, torch.Generator().manual_seed(1), channel=channel,
                    dru=learner.dru, noisy_channel=True, observers=[target])
    # the receiver's (agent index 1) Q-value at the last step only
    trace.q_taken[1, :, 1].sum().backward()
    net = learner.net
    sender = [p.grad[0] for p in (net.out_fc2.weight, net.gru1.w_ih, net.lookup)
              if p.grad is not None]
    if net.lookup.grad is not None:  # lookup rows of group 0 only
        sender[-1] = net.lookup.grad[: net.vocab]
    return float(sum(g.abs().sum() for g in sender))


def test_dial_gradient_flows_from_receiver_to_sender():
    assert _sender_grad_from_receiver("dial") > 0


def test_rial_no_gradient_through_channel():
    assert _sender_grad_from_receiver("rial") == 0


def test_ns_mode_gives_agents_different_weights():
    torch.manual_seed(0)
    cfg = _small(game="switch", share_parameters=False)
    net = build_network(cfg, cfg.make_game())
    assert net.gru1.w_hh.shape[0] == 3
    assert not torch.equal(net.gru1.w_hh[0], net.gru1.w_hh[1])
    shared = build_network(_small(game="switch"), cfg.make_game())
    assert shared.gru1.w_hh.shape[0] == 1


def test_ns_copy_init_starts_every_agent_from_one_network():
    """ns_init="copy" (the original code's NS mode): the same weights in every group,
    drawn with the same random numbers as the independent draw's group 0."""
    torch.manual_seed(0)
    independent = build_network(_small(game="switch", share_parameters=False),
                                _small(game="switch").make_game())
    torch.manual_seed(0)
    cfg = _small(game="switch", share_parameters=False, ns_init="copy")
    copied = build_network(cfg, cfg.make_game())
    g = copied.spec.groups
    for (name, p), q in zip(copied.named_parameters(), independent.parameters(), strict=True):
        rows = p.view(g, -1)
        assert all(torch.equal(rows[0], rows[a]) for a in range(g)), name
        assert torch.equal(rows[0], q.view(g, -1)[0]), name
    # copies, not one tensor: the agents can still learn apart
    with torch.no_grad():
        copied.out_fc2.weight[1] += 1.0
    assert not torch.equal(copied.out_fc2.weight[0], copied.out_fc2.weight[1])


def test_ns_outputs_depend_only_on_own_weights():
    torch.manual_seed(0)
    cfg = _small(game="switch", share_parameters=False)
    game = cfg.make_game()
    net = build_network(cfg, game).eval()
    batch = game.reset(8, torch.Generator().manual_seed(0))
    args = (game.observe(batch, 0), torch.zeros(8, 3, 1), torch.full((8, 3), 2),
            net.initial_state(8))
    q0, _, _ = net(*args)
    with torch.no_grad():
        net.out_fc2.weight[2] += 1.0  # perturb agent 3's head only
    q1, _, _ = net(*args)
    assert torch.equal(q0[:, :2], q1[:, :2])
    assert not torch.equal(q0[:, 2], q1[:, 2])


@pytest.mark.parametrize("share", [True, False])
def test_zero_state_shortcut_matches_explicit_zeros(share):
    """h=None (the first step, recurrent matmuls skipped) equals initial_state(): bit for bit
    in outputs and new state, to rounding in the gradients."""
    torch.manual_seed(0)
    cfg = _small(game="switch", share_parameters=share)
    game = cfg.make_game()
    net = build_network(cfg, game).train()
    batch = game.reset(8, torch.Generator().manual_seed(0))
    args = (game.observe(batch, 0), torch.rand(8, 3, 1), torch.full((8, 3), 2))
    results = []
    for h in (None, net.initial_state(8)):
        net.zero_grad()
        q, m, (h1, h2) = net(*args, h)
        (q.sum() + m.sum() + h2.sum()).backward()
        grads = [torch.zeros_like(p) if p.grad is None else p.grad.clone()  # w_hh unused
                 for p in net.parameters()]
        results.append([q, m, h1, h2, *grads])
    for i, (a, b) in enumerate(zip(*results, strict=True)):
        if i < 4:  # forward: the same arithmetic
            assert torch.equal(a, b)
        else:  # gradients: the bias gradient is summed in another order
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)


def test_td_target_gamma_one_with_terminal_masking():
    # T=3, B=2, n=1.  Episode 0 ends at step 1 (Tell, reward -1); episode 1 runs to the end.
    q = torch.tensor([[[0.5], [0.1]], [[0.2], [0.3]], [[9.0], [0.4]]])
    target_max = torch.tensor([[[7.0], [7.0]], [[0.6], [0.8]], [[5.0], [0.9]]])
    trace = td_trace(
        rewards=torch.tensor([[0.0, 0.0], [-1.0, 0.0], [0.0, 1.0]]),
        alive=torch.tensor([[True, True], [True, True], [False, True]]),
        terminal=torch.tensor([[False, False], [True, False], [False, True]]),
        q_taken=q,
        target_max=target_max,
    )
    # y: ep0: t0 = 0 + 0.6, t1 = -1 (terminal), t2 masked; ep1: t0 = 0.8, t1 = 0.9, t2 = 1
    expected = ((0.6 - 0.5) ** 2 + (-1 - 0.2) ** 2 + (0.8 - 0.1) ** 2 + (0.9 - 0.3) ** 2
                + (1 - 0.4) ** 2) / 2
    assert td_loss(trace, gamma=1.0).item() == pytest.approx(expected)
    # gamma scales only the bootstrap
    expected_half = ((0.3 - 0.5) ** 2 + (-1 - 0.2) ** 2 + (0.4 - 0.1) ** 2 + (0.45 - 0.3) ** 2
                     + (1 - 0.4) ** 2) / 2
    assert td_loss(trace, gamma=0.5).item() == pytest.approx(expected_half)


def test_target_network_resets_every_100_epochs(monkeypatch):
    calls = []
    original = QLearning.sync_target

    def counting(self, net):
        calls.append(True)
        original(self, net)

    monkeypatch.setattr(QLearning, "sync_target", counting)
    train(_small(epochs=250, eval_every=250), quiet=True)
    assert len(calls) == 2  # before epochs 100 and 200


def test_target_network_frozen_between_resets():
    torch.manual_seed(0)
    cfg = _small()
    learner = Learner(cfg, cfg.make_game())
    before = {k: v.clone() for k, v in learner.target.state_dict().items()}
    gen = torch.Generator().manual_seed(0)
    for _ in range(3):
        learner.train_epoch(gen)
    after = learner.target.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before if "running" not in k
               and "num_batches" not in k)
    assert not torch.equal(learner.net.gru1.w_hh, learner.target.gru1.w_hh)
    learner.algorithm.sync_target(learner.net)
    assert torch.equal(learner.net.gru1.w_hh, learner.target.gru1.w_hh)


def test_index_to_bits():
    assert index_to_bits(torch.tensor([0, 1, 2, 3, 5]), 3).tolist() == [
        [0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [1, 0, 1]]


@pytest.mark.parametrize("method", ["dial", "rial", "nocomm"])
@pytest.mark.parametrize("game", ["switch", "colour-digit", "multi-step"])
@pytest.mark.parametrize("share", [True, False])
def test_every_method_runs_on_every_game(method, game, share):
    cfg = TrainConfig(game=game, method=method, share_parameters=share, hidden=8, epochs=2,
                      batch_size=4, eval_every=2, eval_episodes=8)
    result = train(cfg, quiet=True)
    assert len(result.history) == 1
    assert torch.isfinite(torch.tensor(result.final["loss"]))


def test_parity_dial_learns():
    """End to end: a broken gradient path through the channel fails this test."""
    result = train(TrainConfig(game="parity", method="dial", epochs=400, eval_every=50,
                               eval_episodes=500), quiet=True)
    best = max(row["test_normalised"] for row in result.history)
    assert best >= 0.95, result.history
    assert result.final["test_normalised"] >= 0.95


def test_nocomm_cannot_solve_parity():
    result = train(TrainConfig(game="parity", method="nocomm", epochs=200, eval_every=100,
                               hidden=32, eval_episodes=2000), quiet=True)
    assert abs(result.final["test_normalised"]) < 0.1


def test_bad_config_rejected():
    with pytest.raises(ProtocolscopeError, match="method"):
        TrainConfig(method="telepathy")
    with pytest.raises(ProtocolscopeError, match="epochs"):
        TrainConfig(epochs=0)
    with pytest.raises(ProtocolscopeError, match="n_agents"):
        TrainConfig(game="switch", n_agents=1)
    with pytest.raises(ProtocolscopeError, match="sigma"):
        TrainConfig(sigma=-1.0)
    with pytest.raises(ProtocolscopeError, match="no option"):
        TrainConfig(game="parity", n_agents=3)


def test_default_sigma_per_game():
    assert TrainConfig(game="switch").sigma == 2.0
    assert TrainConfig(game="multi-step").sigma == 0.5
    assert TrainConfig(game="multi-step", sigma=1.0).sigma == 1.0
