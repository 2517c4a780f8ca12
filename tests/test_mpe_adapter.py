"""The ParallelEnv adapter (protocolscope/games/parallel_env.py) on a tiny hand-made
environment, so every number is computed by hand: episodes of different lengths, the
word written into the environment's step, the channel, the reward shift, the one-line
errors.  Needs gymnasium only (for the spaces), not mpe2."""

from __future__ import annotations

import numpy as np
import pytest
import torch

spaces = pytest.importorskip("gymnasium").spaces

from protocolscope.errors import ProtocolscopeError  # noqa: E402
from protocolscope.games.base import OptionSpec  # noqa: E402
from protocolscope.games.parallel_env import (  # noqa: E402
    EnvDeclaration,
    MessageRoute,
    ParallelEnvGame,
)


class Countdown:
    """A ParallelEnv: the speaker "s" sees a bit and says one of 2 words; the listener "l"
    sees [1, one-hot of the word said last step] and moves 0 or 1.  Every step pays both
    agents 1 when l's move equals the bit.  The episode is truncated after 1 + seed % 3
    steps; the bit is (seed // 3) % 2."""

    possible_agents = ["s", "l"]
    steps_taken = 0  # over all copies, to count the environment's work

    def __init__(self, obs_len: int = 3) -> None:
        self.obs_len = obs_len
        self.agents: list[str] = []

    def action_space(self, name):
        return spaces.Discrete(2)

    def observation_space(self, name):
        return spaces.Box(-np.inf, np.inf, (1 if name == "s" else 3,), np.float32)

    def _obs(self, word):
        heard = np.zeros(self.obs_len, np.float32)
        heard[0] = 1.0
        if word is not None:
            heard[1 + word] = 1.0
        return {"s": np.array([self.bit], np.float32), "l": heard}

    def reset(self, seed=None, options=None):
        self.length, self.bit, self.t = 1 + seed % 3, (seed // 3) % 2, 0
        self.agents = list(self.possible_agents)
        return self._obs(None), {a: {} for a in self.agents}

    def step(self, actions):
        Countdown.steps_taken += 1
        self.t += 1
        r = float(actions["l"] == self.bit)
        obs = self._obs(actions["s"])
        over = self.t >= self.length
        names = list(self.agents)
        if over:
            self.agents = []
        return (obs, dict.fromkeys(names, r), dict.fromkeys(names, False),
                dict.fromkeys(names, over), {a: {} for a in names})


class CountdownGame(ParallelEnvGame):
    name = "countdown"
    description = "test"
    options = (OptionSpec("n_steps", 3, "horizon"),)
    declaration = EnvDeclaration(make=Countdown,
                                 routes=(MessageRoute("s", "l", vocab=2, obs_slice=(1, 3)),))
    reference_low, reference_high = 0.5, 2.5

    def __init__(self, n_steps: int = 3) -> None:
        self._setup(n_steps)


def test_spaces_words_and_views_by_hand():
    game = CountdownGame()
    assert (game.n_agents, game.n_actions, game.message_bits, game.obs_shape) == (2, 2, 1, (1,))
    assert game.moves == [1, 2] and game.oracle_reward() == 2.0
    # s: one move (0) x 2 words; l: 2 moves and no word
    assert game.env_actions(torch.tensor([[1, 1]]), torch.tensor([[[1.0], [1.0]]])).tolist() \
        == [[1, 1]]  # s's illegal move 1 is the no-op 0, plus 1 * word 1
    raw = torch.tensor([[[1.0, 0, 0], [1.0, 0.0, 1.0]]])
    assert game.view(raw).tolist() == [[[1.0], [1.0]]]  # l's heard slice is cut out
    assert game.heard_bits(raw).tolist() == [[[0.0], [1.0]]]  # word 1 -> bit 1


def test_episodes_of_different_lengths_end_once_and_stop_stepping():
    game = CountdownGame(n_steps=3)
    gen = torch.Generator().manual_seed(7)
    seeds = game.episode_seeds(6, torch.Generator().manual_seed(7))
    batch = game.reset(6, gen)
    assert batch.state["seed"].tolist() == seeds and all(s % 2 == 0 for s in seeds)
    lengths = np.array([1 + s % 3 for s in seeds])
    bits = np.array([(s // 3) % 2 for s in seeds])
    before = Countdown.steps_taken
    total = torch.zeros(6)
    ends = []
    for t in range(3):
        actions = torch.tensor([[0, 1]] * 6)
        reward, terminal = game.step(batch, t, actions, torch.zeros(6, 2, 1))
        total += reward
        ends.append(terminal)
    ends = torch.stack(ends).numpy()
    assert (ends.sum(0) == 1).all() and (ends.argmax(0) == lengths - 1).all()
    assert Countdown.steps_taken - before == lengths.sum()  # ended copies are not stepped
    np.testing.assert_allclose(total.numpy(), lengths * (bits == 1) - 0.5)  # the shift
    assert len(game._free) >= 6  # every copy is free again


def test_the_horizon_truncates_longer_episodes():
    game = CountdownGame(n_steps=1)
    batch = game.reset(20, torch.Generator().manual_seed(0))
    _, terminal = game.step(batch, 0, torch.zeros(20, 2, dtype=torch.long))
    assert terminal.all() and batch.done.all()


def test_the_word_sent_is_the_word_delivered_and_the_channel_is_linear():
    game = CountdownGame()
    batch = game.reset(4, torch.Generator().manual_seed(1))
    said = torch.tensor([[[1.0], [0.0]], [[0.0], [0.0]], [[1.0], [1.0]], [[0.0], [1.0]]])
    game.step(batch, 0, torch.zeros(4, 2, dtype=torch.long), said)
    assert batch.state["words"][:, 0].tolist() == [[1, -1], [0, -1], [1, -1], [0, -1]]
    assert game.heard_bits(batch.state["raw"])[:, 1, 0].tolist() == [1.0, 0.0, 1.0, 0.0]
    sent = torch.rand(4, 2, 1, requires_grad=True)
    heard = game.receive(batch, 1, sent)
    assert torch.equal(heard[:, 1], sent[:, 0]) and heard[:, 0].eq(0).all()
    heard.sum().backward()  # DIAL's gradient crosses: d heard / d sent_s = 1
    assert sent.grad[:, 0].eq(1).all() and sent.grad[:, 1].eq(0).all()
    assert game.heard(batch, 1)[0].tolist() == [[False, False], [True, False]]
    assert not game.heard(batch, 0).any()


def test_a_wrong_slice_is_an_error():
    class Wrong(CountdownGame):
        declaration = EnvDeclaration(make=lambda: Countdown(obs_len=3),
                                     routes=(MessageRoute("s", "l", 2, (0, 2)),))

    game = Wrong()
    batch = game.reset(2, torch.Generator().manual_seed(0))
    with pytest.raises(ProtocolscopeError, match="declaration does not describe"):
        game.step(batch, 0, torch.zeros(2, 2, dtype=torch.long), torch.ones(2, 2, 1))


@pytest.mark.parametrize("routes, message", [
    ((MessageRoute("s", "l", 3, (1, 4)),), "not moves x 3 words"),
    ((MessageRoute("s", "x", 2, (1, 3)),), "names agent 'x'"),
    ((MessageRoute("s", "l", 2, (1, 3)), MessageRoute("l", "l", 2, (1, 3))), "hears two"),
    ((MessageRoute("s", "l", 2, (2, 4)),), "does not hold a one-hot"),
])
def test_undeclarable_environments_are_one_line_errors(routes, message):
    class Bad(CountdownGame):
        declaration = EnvDeclaration(make=Countdown, routes=routes)

    with pytest.raises(ProtocolscopeError, match=message) as err:
        Bad()
    assert "\n" not in str(err.value)


def test_a_changing_observation_shape_is_an_error():
    game = CountdownGame()
    batch = game.reset(1, torch.Generator().manual_seed(0))
    game._envs[batch.state["slot"][0]].obs_len = 4
    with pytest.raises(ProtocolscopeError, match="l's observation changed shape to"):
        game.step(batch, 0, torch.zeros(1, 2, dtype=torch.long))


def test_continuous_actions_are_undeclarable():
    class Box(Countdown):
        def action_space(self, name):
            return spaces.Box(0.0, 1.0, (2,))

    class Bad(CountdownGame):
        declaration = EnvDeclaration(make=Box, routes=(MessageRoute("s", "l", 2, (1, 3)),))

    with pytest.raises(ProtocolscopeError, match="only Discrete actions"):
        Bad()


def test_vector_observations_go_through_the_task_mlp():
    """CNet's "vector" kind: TaskNet = ReLU(fc2(ReLU(BN(fc1(o))))), by hand in eval mode
    (running statistics 0 and 1), and the whole step equals the image path's on the same
    weights with observations of shape (d,)."""
    from protocolscope.model.cnet import CNet, CNetSpec

    torch.manual_seed(0)
    spec = CNetSpec(n_agents=2, n_actions=3, message_bits=2, message_outputs=2,
                    obs_kind="vector", obs_shape=(4,), hidden=8, n_steps=2)
    net = CNet(spec).eval()
    obs = torch.randn(5, 2, 4)
    w1, b1 = net.task_fc1.weight[0], net.task_fc1.bias[0]
    w2, b2 = net.task_fc2.weight[0], net.task_fc2.bias[0]
    by_hand = torch.relu(torch.relu((obs @ w1 + b1) / (1 + 1e-5) ** 0.5) @ w2 + b2)
    torch.testing.assert_close(net.embed_task(obs)[0], by_hand.reshape(10, 8))
    image = CNet(CNetSpec(**{**spec.__dict__, "obs_kind": "image"})).eval()
    image.load_state_dict(net.state_dict())
    args = (torch.rand(5, 2, 2), torch.zeros(5, 2, dtype=torch.long), None)
    q, m, _ = net(obs, *args)
    q_img, m_img, _ = image(obs, *args)
    assert torch.equal(q, q_img) and torch.equal(m, m_img)
    q_other, _, _ = net(obs + 1, *args)
    assert not torch.equal(q, q_other)  # the observation matters


def test_without_mpe2_the_games_say_how_to_install(monkeypatch, capsys, tmp_path):
    import sys

    from protocolscope.cli import main
    from protocolscope.games import make_game

    monkeypatch.setitem(sys.modules, "mpe2", None)  # as if it were not installed
    with pytest.raises(ProtocolscopeError,
                       match=r"^mpe-reference needs mpe2: pip install 'protocolscope\[mpe\]'"):
        make_game("mpe-reference")
    assert main(["train", "mpe-speaker-listener", "--epochs", "1", "--out",
                 str(tmp_path / "run")]) == 2
    assert "needs mpe2: pip install 'protocolscope[mpe]'" in capsys.readouterr().err
    assert main(["rollout", "--episodes", "20"]) == 0  # the other games, without the MPE ones
    out = capsys.readouterr().out
    assert "lewis" in out and "mpe-" not in out
