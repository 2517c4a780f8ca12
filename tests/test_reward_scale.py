"""The learner options for rewards of any size: reward_scale, the Huber TD loss and the
epsilon decay (docs/learners.md, "Rewards of any size")."""

import pytest
import torch
from conftest import td_trace

from protocolscope.algorithms.pg import returns
from protocolscope.algorithms.qlearning import td_loss
from protocolscope.config import TrainConfig
from protocolscope.errors import ProtocolscopeError
from protocolscope.training.learner import Learner


def _trace():
    # T=3, B=2, n=1: episode 0 ends at step 1, episode 1 runs to the end
    return td_trace(
        rewards=torch.tensor([[0.0, -20.0], [-10.0, 0.0], [0.0, 30.0]]),
        alive=torch.tensor([[True, True], [True, True], [False, True]]),
        terminal=torch.tensor([[False, False], [True, False], [False, True]]),
        q_taken=torch.tensor([[[0.5], [0.1]], [[0.2], [0.3]], [[9.0], [0.4]]]),
        target_max=torch.tensor([[[7.0], [7.0]], [[0.6], [0.8]], [[5.0], [0.9]]]),
    )


def _naive_errors(trace, gamma, scale):
    """The TD errors y - Q written out one (t, b) at a time."""
    out = []
    t_len, b_len = trace.rewards.shape
    for b in range(b_len):
        for t in range(t_len):
            if not trace.alive[t, b]:
                continue
            y = scale * float(trace.rewards[t, b])
            if not trace.terminal[t, b] and t + 1 < t_len:
                y += gamma * float(trace.extras["target_max"][t + 1, b, 0])
            out.append(y - float(trace.q_taken[t, b, 0]))
    return out


@pytest.mark.parametrize("scale", [1.0, 0.1])
@pytest.mark.parametrize("kind", ["squared", "huber"])
def test_td_loss_matches_a_naive_oracle(scale, kind):
    trace = _trace()
    errors = _naive_errors(trace, 0.9, scale)
    rho = (lambda d: d * d) if kind == "squared" else (
        lambda d: d * d if abs(d) <= 1 else 2 * abs(d) - 1)
    expected = sum(rho(d) for d in errors) / 2  # B * n = 2
    got = td_loss(trace, gamma=0.9, reward_scale=scale, rho=kind).item()
    assert got == pytest.approx(expected, rel=1e-6)


def test_huber_is_the_squared_error_below_one_and_linear_beyond():
    base = _trace()
    trace = td_trace(torch.zeros_like(base.rewards), base.alive, base.terminal,
                     torch.tensor([[[0.5], [-0.25]], [[3.0], [-4.0]], [[0.0], [1.0]]]),
                     target_max=torch.zeros_like(base.extras["target_max"]))
    # alive errors: 0.5 (t0 b0), 3.0 -> -3 (t1 b0), 0.25, 4.0, -1.0 (b1)
    expected = (0.25 + 5.0 + 0.0625 + 7.0 + 1.0) / 2
    assert td_loss(trace, 1.0, rho="huber").item() == pytest.approx(expected)


def test_pg_returns_scale_with_the_rewards():
    rewards = torch.tensor([[1.0, -2.0], [3.0, 0.5]])
    torch.testing.assert_close(returns(rewards * 0.1, 0.9), returns(rewards, 0.9) * 0.1)


def test_epsilon_decays_linearly_then_stays():
    cfg = TrainConfig(game="switch", epsilon=0.05, epsilon_start=1.0, epsilon_decay=100)
    assert cfg.epsilon_at(0) == 1.0
    assert cfg.epsilon_at(50) == pytest.approx(0.525)
    assert cfg.epsilon_at(100) == cfg.epsilon_at(5000) == cfg.epsilon_at(None) == 0.05
    assert TrainConfig(game="switch").epsilon_at(0) == 0.05  # the paper: constant


@pytest.mark.parametrize("fields, seen_in, expected", [
    ({"epsilon": 0.1, "epsilon_start": 0.9, "epsilon_decay": 2}, lambda kw: kw["epsilon"],
     [0.9, 0.5, 0.1]),
    ({"sigma": 1.0, "sigma_start": 0.0, "sigma_ramp": 2}, lambda kw: kw["dru"].sigma,
     [0.0, 0.5, 1.0]),
], ids=["epsilon", "sigma"])
def test_the_learner_plays_each_epoch_with_its_scheduled_value(monkeypatch, fields, seen_in,
                                                                expected):
    import protocolscope.algorithms.dial as learner_module  # DIAL's epoch plays the rollout

    seen = []
    original = learner_module.rollout

    def spy(*args, **kwargs):
        seen.append(seen_in(kwargs))
        return original(*args, **kwargs)

    monkeypatch.setattr(learner_module, "rollout", spy)
    cfg = TrainConfig(game="switch", n_agents=3, epochs=3, batch_size=4, hidden=8, **fields)
    learner = Learner(cfg, cfg.make_game())
    gen = torch.Generator().manual_seed(0)
    for epoch in range(3):
        learner.train_epoch(gen, epoch)
    assert seen == pytest.approx(expected)


@pytest.mark.parametrize("fields, message", [
    ({"epsilon_decay": 10}, "and epsilon_decay .* go together"),
    ({"epsilon_start": 1.0}, "and epsilon_decay .* go together"),
    ({"epsilon_start": 1.5, "epsilon_decay": 10}, "epsilon_start must be in [0, 1]"),
    ({"epsilon_start": 1.0, "epsilon_decay": 10, "compile": True},
     "compile and epsilon_decay do not combine"),
    ({"reward_scale": 0.0}, "reward_scale must be > 0"),
    ({"td_loss": "abs"}, "unknown td_loss 'abs'"),
    ({"td_loss": "huber", "method": "pg"}, "td_loss 'huber' is a loss of TD errors; method "
                                           "'pg' has none"),
])
def test_bad_settings_are_one_line_errors(fields, message):
    with pytest.raises(ProtocolscopeError, match=message.replace("[", r"\[").replace(
            "]", r"\]")):
        TrainConfig(game="switch", **fields)


def test_reward_scale_changes_learning_not_the_reported_rewards():
    """Reported rewards are the game's: scaling changes the loss, not the episodes' rewards
    of the first epoch (the same seed plays the same episodes before any update)."""
    from protocolscope.training.loop import train

    base = dict(game="switch", n_agents=3, epochs=1, batch_size=8, hidden=8,
                eval_every=1, eval_episodes=8, valid_episodes=0)
    plain = train(TrainConfig(**base), quiet=True)
    scaled = train(TrainConfig(**base, reward_scale=0.1), quiet=True)
    assert plain.history[0]["train_reward"] == scaled.history[0]["train_reward"]
    assert plain.history[0]["loss"] != scaled.history[0]["loss"]
