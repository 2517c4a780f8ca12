"""The algorithm interface and the two algorithms beyond the paper (issue 25): policy
gradient and the Gumbel-softmax channel, each against a hand-computed case, then on
every game through training, populations, resume and the analyses."""

import math
from types import SimpleNamespace

import pytest
import torch

import protocolscope as ps
from protocolscope import TrainConfig, train, train_population
from protocolscope.algorithms import ALGORITHMS, METHODS, algorithm_class, get_channel
from protocolscope.algorithms.gumbel import GumbelChannel, straight_through
from protocolscope.algorithms.pg import PolicyGradient, returns, sample_categorical
from protocolscope.model.dru import DRU
from protocolscope.training.loop import read_metrics


def test_every_algorithm_is_one_file_with_a_channel():
    assert METHODS == ("dial", "rial", "nocomm", "pg", "gumbel", "ppo", "ppo-words",
                       "ppo-nocomm")
    for name, cls in ALGORITHMS.items():
        assert cls.name == name and cls.channel_class.name == name
        assert cls.__module__ == f"protocolscope.algorithms.{cls.__module__.split('.')[-1]}"
    assert [get_channel(m, 3).message_outputs for m in METHODS] == [3, 8, 0, 8, 8, 3, 8, 0]
    assert [algorithm_class(m).has_target for m in METHODS] == (
        [True] * 3 + [False, True] + [False] * 3)
    assert [get_channel(m, 1).gradient_crosses for m in METHODS] == [
        True, False, False, False, True, True, False, False]


# ------------------------------------------------------------- policy gradient


def _pg(**kw):
    kw.setdefault("advantage_norm", False)  # the textbook estimator, by hand
    return PolicyGradient(TrainConfig(method="pg", **kw))


def test_policy_gradient_loss_and_gradient_on_one_step_two_actions():
    """One agent, one step, actions {0, 1} with logits (a, b), action 0 taken, reward r,
    value V: L = -(r - V) log p0 + c_v (r - V)^2 - c_e H(p), by hand."""
    a, b, r, v, c_v, c_e = 0.3, -0.5, 1.0, 0.25, 0.5, 0.1
    logits = torch.tensor([[[a, b]]], requires_grad=True)  # (B=1, n=1, 2)
    value = torch.tensor([[[v]]], requires_grad=True)
    trace = SimpleNamespace(
        scores=logits.unsqueeze(0), actions=torch.zeros(1, 1, 1, dtype=torch.long),
        rewards=torch.tensor([[r]]), alive=torch.ones(1, 1, dtype=torch.bool),
        extras={"masks": torch.ones(1, 1, 1, 2, dtype=torch.bool),
                "values": value.unsqueeze(0)[..., 0]})
    loss = _pg(value_coef=c_v, entropy_coef=c_e).loss(trace, 1)
    p0 = math.exp(a) / (math.exp(a) + math.exp(b))
    p1 = 1 - p0
    ent = -(p0 * math.log(p0) + p1 * math.log(p1))
    expected = -(r - v) * math.log(p0) + c_v * (r - v) ** 2 - c_e * ent
    assert float(loss[0].detach()) == pytest.approx(expected, rel=1e-6)
    loss.sum().backward()
    # d/da: -(r - V)(1 - p0) - c_e dH/da, dH/da = -p0 p1 (log p0 - log p1)
    d_ent_da = -p0 * p1 * (math.log(p0) - math.log(p1))
    assert float(logits.grad[0, 0, 0]) == pytest.approx(-(r - v) * (1 - p0) - c_e * d_ent_da,
                                                       rel=1e-5)
    assert float(logits.grad[0, 0, 1]) == pytest.approx(-float(logits.grad[0, 0, 0]),
                                                       rel=1e-5)
    assert float(value.grad[0, 0, 0]) == pytest.approx(-2 * c_v * (r - v), rel=1e-6)


def test_the_word_enters_the_policy_gradient():
    """With a word sent, log pi(m) joins log pi(u) and H(pi_m) joins the entropy."""
    logits = torch.tensor([[[0.0, 0.0]]])
    words = torch.tensor([[[0.7, -0.2]]], requires_grad=True)
    trace = SimpleNamespace(
        scores=logits.unsqueeze(0), actions=torch.zeros(1, 1, 1, dtype=torch.long),
        rewards=torch.tensor([[2.0]]), alive=torch.ones(1, 1, dtype=torch.bool),
        extras={"masks": torch.ones(1, 1, 1, 2, dtype=torch.bool),
                "values": torch.zeros(1, 1, 1), "words": torch.ones(1, 1, 1, dtype=torch.long),
                "message_scores": words.unsqueeze(0)})
    loss = _pg(entropy_coef=0.0).loss(trace, 1)
    q1 = math.exp(-0.2) / (math.exp(0.7) + math.exp(-0.2))
    expected = -2.0 * (math.log(0.5) + math.log(q1)) + 0.5 * 4.0
    assert float(loss[0].detach()) == pytest.approx(expected, rel=1e-6)
    loss.sum().backward()
    assert float(words.grad[0, 0, 1]) == pytest.approx(-2.0 * (1 - q1), rel=1e-5)


def test_dead_steps_and_illegal_actions_are_masked():
    trace = SimpleNamespace(
        scores=torch.tensor([[[[5.0, 1.0]]], [[[0.0, 3.0]]]]),
        actions=torch.tensor([[[1]], [[0]]]), rewards=torch.tensor([[1.0], [0.0]]),
        alive=torch.tensor([[True], [False]]),
        extras={"masks": torch.tensor([[[[False, True]]], [[[True, True]]]]),
                "values": torch.zeros(2, 1, 1)})
    loss = _pg(entropy_coef=0.5).loss(trace, 1)
    # step 0: the only legal action has probability 1: log p = 0 and H = 0; step 1 is dead
    assert float(loss[0].detach()) == pytest.approx(0.5 * 1.0, abs=1e-6)


def test_returns_by_hand():
    rewards = torch.tensor([[1.0, 0.0], [0.0, 2.0], [3.0, 0.0]])
    got = returns(rewards, 0.5)
    assert got.tolist() == [[1.75, 1.0], [1.5, 2.0], [3.0, 0.0]]


def test_sample_categorical_frequencies_and_zero_probability():
    probs = torch.tensor([0.0, 0.2, 0.0, 0.8]).expand(20000, 4)
    draws = sample_categorical(probs, torch.Generator().manual_seed(0))
    counts = torch.bincount(draws, minlength=4).float() / 20000
    assert counts[0] == 0 and counts[2] == 0
    assert float(counts[1]) == pytest.approx(0.2, abs=0.01)
    # one generator per member: member k draws what a lone generator of k draws
    gens = [torch.Generator().manual_seed(s) for s in (3, 4)]
    both = sample_categorical(probs[:200], gens)
    alone = sample_categorical(probs[:100], torch.Generator().manual_seed(4))
    assert torch.equal(both[100:], alone)


# ------------------------------------------------------------- Gumbel-softmax


def test_straight_through_forward_is_the_word_and_gradient_the_relaxed_sample():
    """Two words (1 bit): sent = y_st @ [[0], [1]] is the hard bit in the forward pass;
    its gradient is d y1 / d l = y1 (1 - y1) / tau for l1 and -y0 y1 / tau for l0."""
    tau = 0.5
    logits = torch.tensor([0.2, 0.9], requires_grad=True)
    noise = torch.tensor([0.4, -0.6])
    y = straight_through(logits, noise, tau)
    assert y.tolist() == [1.0, 0.0]  # argmax(l + g) = 0
    sent = (y @ torch.tensor([[0.0], [1.0]]))[0]
    assert float(sent.detach()) == 0.0
    sent.backward()
    z = (logits.detach() + noise) / tau
    y0, y1 = torch.softmax(z, -1).tolist()
    assert logits.grad.tolist() == pytest.approx([-y0 * y1 / tau, y1 * (1 - y1) / tau],
                                                 rel=1e-5)


def test_gumbel_channel_sends_words_in_training_and_the_argmax_at_test():
    channel = GumbelChannel(2, temperature=1.0)
    m = torch.randn(64, 2, 4, generator=torch.Generator().manual_seed(0), requires_grad=True)
    train_sent = channel.send(m, dru=DRU(), epsilon=0.0, noisy_channel=True,
                              generator=torch.Generator().manual_seed(1))
    assert set(train_sent.channel.detach().unique().tolist()) <= {0.0, 1.0}
    assert train_sent.channel.requires_grad  # the gradient crosses
    test_sent = channel.greedy(m, 0.0)
    index = m.argmax(-1)
    assert torch.equal(test_sent.discrete, torch.stack([index & 1, index >> 1], -1).float())
    assert channel.deliver(train_sent.channel) is train_sent.channel


# ------------------------------------------------------------- on every game

GAMES = {"switch": {}, "colour-digit": {}, "multi-step": {}, "parity": {},
         "lewis": {"game_params": {"n_objects": 4}}}


def _cfg(game, method, **kw):
    base = dict(game=game, method=method, hidden=16, batch_size=8, epochs=6, eval_every=3,
                eval_episodes=16, target_update=2, **GAMES.get(game, {}))
    base.update(kw)
    return TrainConfig(**base)


@pytest.mark.parametrize("method", ["pg", "gumbel"])
@pytest.mark.parametrize("game", sorted(GAMES))
def test_new_methods_train_resume_and_run_as_populations(tmp_path, game, method):
    cfg = _cfg(game, method)
    full = train(cfg, tmp_path / "full", quiet=True)
    assert all(math.isfinite(r["loss"]) for r in full.history)
    train(TrainConfig(**{**cfg.to_dict(), "epochs": 3}), tmp_path / "part", quiet=True)
    train(cfg, tmp_path / "part", resume=True, quiet=True)

    def rows(path):
        return [{k: v for k, v in r.items() if k != "wall_s"}
                for r in read_metrics(path / "metrics.csv")]

    assert rows(tmp_path / "part") == rows(tmp_path / "full")
    pop = train_population(cfg, [0, 1], tmp_path / "pop", quiet=True)
    assert pop[0].history[-1]["test_reward"] == pytest.approx(full.history[-1]["test_reward"],
                                                             abs=1e-6)
    ckpt = ps.load_checkpoint(tmp_path / "full" / "checkpoint.pt")
    record = ps.evaluate(ckpt, episodes=16)
    assert math.isfinite(record["normalised_reward"])
    episodes = ps.sample_episodes(ckpt, n_episodes=16)
    assert episodes.messages.shape[0] == 16


def test_pg_checkpoint_holds_no_target_and_still_resumes(tmp_path):
    cfg = _cfg("switch", "pg")
    train(cfg, tmp_path / "run", quiet=True)
    raw = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert "target" not in raw and "optimizer" in raw


@pytest.mark.parametrize("method", ["pg", "gumbel"])
def test_new_methods_learn_the_lewis_game(method):
    """Two objects, one bit, lr 2e-3: measured (seed 0), pg is at 1.0 of the oracle from
    epoch 100 and gumbel from epoch 400 on.  (At lr 5e-4 gumbel found the protocol at
    epoch 200 and lost it again; docs/learners.md.)"""
    cfg = TrainConfig(game="lewis", method=method, game_params={"n_objects": 2},
                      message_bits=1, epochs=600, eval_every=100, eval_episodes=200,
                      hidden=32, lr=2e-3)
    result = train(cfg, quiet=True)
    assert result.history[-1]["test_normalised"] >= 0.9


@pytest.mark.parametrize("game,method", [("switch", "pg"), ("colour-digit", "gumbel")])
def test_analyze_compare_and_report_read_the_new_methods(tmp_path, capsys, game, method):
    from protocolscope.cli import main

    cfg = _cfg(game, method, epochs=4, eval_every=2)
    for seed in (0, 1):
        train(TrainConfig(**{**cfg.to_dict(), "seed": seed}), tmp_path / f"run{seed}",
              quiet=True)
    ckpt = str(tmp_path / "run0" / "checkpoint.pt")
    assert main(["analyze", ckpt, "--out", str(tmp_path / "analysis"),
                 "--episodes", "64"]) == 0
    assert (tmp_path / "analysis" / "metrics.json").is_file()
    assert main(["report", str(tmp_path / "run0"), "--out", str(tmp_path / "r.html")]) == 0
    assert "<html" in (tmp_path / "r.html").read_text().lower()
    status = main(["compare", str(tmp_path / "run0"), str(tmp_path / "run1"),
                   "--episodes", "64"])
    err = capsys.readouterr().err
    if game == "switch":  # untrained pg tells at once: no message is ever heard
        assert status == 2 and err.count("\n") == 1 and "no message is heard" in err
    else:
        assert status == 0
