"""The MPE games' torch engine (protocolscope/games/mpe_torch.py, ``engine="torch"``):
mpe2's dynamics, observations and rewards step for step, the game's interface number for
number against the mpe2 engine from the same states, its references, training with it,
and that it needs no mpe2."""

from __future__ import annotations

import ast
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import protocolscope as ps
from protocolscope.games import mpe_torch
from protocolscope.games.base import concat_batches
from protocolscope.games.mpe import (
    REFERENCE_DEFAULTS,
    REFERENCES,
    TORCH_REFERENCE_DEFAULTS,
    MPEReference,
    MPESpeakerListener,
    reference_returns,
)
from protocolscope.games.mpe_torch import ReferenceWorld, SpeakerListenerWorld

GAMES = ("mpe-speaker-listener", "mpe-reference")
WORLDS = {"mpe-speaker-listener": SpeakerListenerWorld, "mpe-reference": ReferenceWorld}
TOL = 1e-5


def _mpe2():
    return pytest.importorskip("mpe2", reason="the comparison needs mpe2: pip install "
                                              "'protocolscope[mpe]'")


def _make_env(name: str):
    _mpe2()
    from mpe2 import simple_reference_v3, simple_speaker_listener_v4

    module = simple_speaker_listener_v4 if name == "mpe-speaker-listener" else simple_reference_v3
    return module.parallel_env()


def world_state(world, envs) -> dict[str, torch.Tensor]:
    """The state of mpe2 environments (their unwrapped worlds) as a torch world's."""
    worlds = [env.unwrapped.world for env in envs]
    goal = torch.tensor([[w.landmarks.index(a._goal_b) if a._goal_b is not None else -1
                          for a in w.agents] for w in worlds])
    agents = torch.tensor(np.array([[a.state.p_pos for a in w.agents] for w in worlds]))
    vel = torch.tensor(np.array([[a.state.p_vel for a in w.agents] for w in worlds]))
    landmarks = torch.tensor(np.array([[m.state.p_pos for m in w.landmarks] for w in worlds]))
    return world.initial(goal, agents, landmarks, vel)


def _close(torch_raw: torch.Tensor, obs: dict, names) -> None:
    for a, name in enumerate(names):
        got = torch_raw[a, :len(obs[name])].numpy()
        np.testing.assert_allclose(got, obs[name], rtol=0, atol=TOL, err_msg=name)


@pytest.mark.parametrize("name", GAMES)
def test_the_world_steps_as_mpe2_for_whole_episodes(name):
    """Six seeds, one of them with every agent and landmark on one point (the scenarios
    collide nothing: mpe2 applies no contact force there either), random moves and
    words over the environment's whole action space, 25 steps."""
    world = WORLDS[name]()
    seeds = range(6)
    envs = [_make_env(name) for _ in seeds]
    first = [env.reset(seed=seed)[0] for seed, env in zip(seeds, envs, strict=True)]
    pile = envs[0].unwrapped.world  # everything on the first agent's position
    for entity in pile.agents[1:] + pile.landmarks:
        entity.state.p_pos = pile.agents[0].state.p_pos.copy()
    first[0] = {agent: envs[0].unwrapped.observe(agent) for agent in envs[0].possible_agents}
    state = world_state(world, envs)
    for env in envs:  # the colours are constants of the scenario: the world's own
        colours = [m.color for m in env.unwrapped.world.landmarks]
        assert np.array_equal(world.colour.numpy(), np.array(colours))
    names = envs[0].possible_agents
    assert tuple(names) == world.agent_names
    for i, obs in enumerate(first):
        _close(world.observe(state)[i], obs, names)
    sizes = [envs[0].action_space(agent).n for agent in names]
    assert sizes == [world.action_space(agent).n for agent in names]
    rng = np.random.default_rng(7)
    for t in range(25):
        actions = np.stack([rng.integers(0, sizes) for _ in seeds])
        if t < 4 and name == "mpe-reference":  # the piled agents push alike: stay piled
            actions[0, 0] = actions[0, 1]
        rewards = world.step(state, torch.from_numpy(actions))
        raw = world.observe(state)
        for i, env in enumerate(envs):
            obs, env_rewards, _, truncs, _ = env.step(
                {agent: int(actions[i, a]) for a, agent in enumerate(names)})
            _close(raw[i], obs, names)
            want = np.array([env_rewards[agent] for agent in names])
            np.testing.assert_allclose(rewards[i].numpy(), want, rtol=0, atol=TOL)
            assert all(truncs.values()) == (t == 24)
    assert not any(env.agents for env in envs)


def _random_play(game, batch, gen):
    bits = game.message_bits
    sent = torch.rand(batch.size, game.n_agents, bits, generator=gen)
    actions = torch.randint(0, game.n_actions, (batch.size, game.n_agents), generator=gen)
    return sent, actions


@pytest.mark.parametrize("speaker", ["learned", "scripted"])
@pytest.mark.parametrize("name", GAMES)
def test_the_torch_game_is_the_mpe2_game_from_the_same_states(name, speaker):
    """observe / receive / action_mask / heard / step and the recorded state agree number
    for number when the torch batch starts from the mpe2 batch's environments."""
    _mpe2()
    slow = ps.make_game(name, speaker=speaker)
    fast = ps.make_game(name, speaker=speaker, engine="torch")
    # the same game but for the engine and the references' episodes
    for attr in ("n_agents", "n_actions", "message_bits", "obs_shape", "moves", "obs_dims",
                 "agent_names", "n_steps"):
        assert getattr(fast, attr) == getattr(slow, attr), attr
    fast.reference_low, fast.reference_high = slow.reference_low, slow.reference_high
    b = 5
    mb = slow.reset(b, torch.Generator().manual_seed(3), split="test")
    envs = [slow._envs[slot] for slot in mb.state["slot"].tolist()]
    tb = fast.start(world_state(fast.world, envs), torch.Generator(), split="test")
    sent = None
    gen = torch.Generator().manual_seed(11)
    for t in range(slow.n_steps):
        for method in ("observe", "action_mask", "heard"):
            assert torch.allclose(getattr(fast, method)(tb, t).float(),
                                  getattr(slow, method)(mb, t).float(), atol=TOL), method
        assert torch.allclose(fast.receive(tb, t, sent), slow.receive(mb, t, sent), atol=TOL)
        sent, actions = _random_play(slow, mb, gen)
        if t % 3 == 0:  # exact bits too, some past the vocabulary
            sent = sent.round()
        got, want = fast.step(tb, t, actions, sent), slow.step(mb, t, actions, sent)
        assert torch.allclose(got[0], want[0], atol=TOL) and torch.equal(got[1], want[1])
        assert torch.equal(fast.said(tb, t, sent), slow.said(mb, t, sent))
        assert torch.allclose(tb.state["raw"], mb.state["raw"], atol=TOL)
        assert torch.equal(tb.done, mb.done)
    assert tb.done.all()
    for key in ("words", "messages", "goal", "target", "live"):
        assert torch.equal(tb.state[key], mb.state[key]), key
    assert tb.state["seed"].tolist() == [-1] * b
    record = fast.record_state(tb)
    assert set(record) == set(slow.record_state(mb))
    assert [s.name for s in fast.state_specs()] == [s.name for s in slow.state_specs()]
    state = {k: v.numpy() for k, v in record.items()}
    assert {k: v.tolist() for k, v in fast.features(state, (b, fast.n_steps, 2)).items()} == {
        k: v.tolist() for k, v in slow.features(
            {k: v.numpy() for k, v in slow.record_state(mb).items()},
            (b, slow.n_steps, 2)).items()}


def test_a_torch_batch_draws_from_its_generator_and_concatenates():
    game = ps.make_game("mpe-reference", engine="torch")
    one = game.reset(6, torch.Generator().manual_seed(4), split="test")
    two = game.reset(6, torch.Generator().manual_seed(4), split="test")
    assert torch.equal(one.state["raw"], two.state["raw"])
    other = game.reset(6, torch.Generator().manual_seed(5))
    assert not torch.equal(one.state["raw"], other.state["raw"])
    assert one.state["agent_pos"].abs().max() <= 1 and one.state["goal"].max() <= 2
    both = concat_batches([one, other])  # a population's batch
    actions = torch.zeros(12, 2, dtype=torch.long)
    reward, _ = game.step(both, 0, actions, torch.zeros(12, 2, game.message_bits))
    alone, _ = game.step(other, 0, actions[6:], torch.zeros(6, 2, game.message_bits))
    assert torch.equal(reward[6:], alone)


def test_the_torch_references_are_the_stored_ones_and_near_mpe2s():
    for name in GAMES:
        game = ps.make_game(name, engine="torch")
        assert (game.reference_low, game.reference_high) == TORCH_REFERENCE_DEFAULTS[(name, 25)]
        game.reference_low = game.reference_high = 0.0  # the returns without the shift
        low, high = reference_returns(game, episodes=1000, seed=0)
        stored_low, stored_high = TORCH_REFERENCE_DEFAULTS[(name, 25)]
        assert low.mean == pytest.approx(stored_low, abs=1e-5)
        assert high.mean == pytest.approx(stored_high, abs=1e-5)
        # the same dynamics on other episodes: within 3 standard errors of the difference
        mpe2_low, mpe2_high = REFERENCE_DEFAULTS[(name, 25)]
        assert abs(low.mean - mpe2_low) < 3 * low.std * np.sqrt(2 / 1000)
        assert abs(high.mean - mpe2_high) < 3 * high.std * np.sqrt(2 / 1000)
    assert REFERENCES == {"mpe2": REFERENCE_DEFAULTS, "torch": TORCH_REFERENCE_DEFAULTS}


def test_another_horizon_measures_the_torch_references():
    game = ps.make_game("mpe-speaker-listener", n_steps=10, engine="torch")
    assert -9.5 < game.reference_low < game.reference_high < -7  # mpe2's: -8.334, -7.910


def test_training_with_the_torch_engine(tmp_path):
    config = ps.TrainConfig(game="mpe-speaker-listener", game_params={"engine": "torch"},
                            epochs=2, batch_size=4, eval_every=2, eval_episodes=4, hidden=8)
    ps.train(config, str(tmp_path / "run"), quiet=True)
    ckpt = ps.load_checkpoint(str(tmp_path / "run" / "checkpoint.pt"))
    assert ckpt.game.engine == "torch" and ckpt.game.world is not None
    evaluated = ps.evaluate(ckpt, episodes=8, seed=1)
    assert np.isfinite(evaluated["mean_reward"])
    if importlib.util.find_spec("mpe2") is not None:  # the same agents in mpe2's own env
        from protocolscope.interop.unwrapped import play_unwrapped

        played = play_unwrapped(ckpt, n_episodes=4, seed=1)
        assert played["mean_reward"] == pytest.approx(
            played["env_return"] - TORCH_REFERENCE_DEFAULTS[("mpe-speaker-listener", 25)][0])


def test_the_command_line_trains_mpe_reference_on_the_torch_engine(tmp_path):
    from protocolscope.cli import main

    out = tmp_path / "ref"
    assert main(["train", "mpe-reference", "--game-param", "engine=torch", "--method",
                 "rial", "--epochs", "1", "--batch-size", "2", "--eval-episodes", "2",
                 "--hidden", "8", "--out", str(out), "--quiet"]) == 0
    assert ps.load_checkpoint(str(out / "checkpoint.pt")).game.engine == "torch"


def test_parallel_api_test_passes_on_the_wrapped_torch_game():
    pytest.importorskip("pettingzoo")
    import warnings

    from pettingzoo.test import parallel_api_test

    from protocolscope.interop.pettingzoo_env import parallel_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        parallel_api_test(parallel_env("mpe-reference", engine="torch"), num_cycles=60)


def test_an_unknown_engine_is_a_one_line_error():
    with pytest.raises(ps.ProtocolscopeError, match="engine must be one of mpe2, torch, "
                                                    "got 'jax'"):
        ps.make_game("mpe-reference", engine="jax")


def _naive_expected_heard(values, vocab):
    """The oracle of hearing="expected": a loop over every bit pattern, its probability the
    product over bits, the word delivered the pattern's index capped at the vocabulary."""
    k = len(values)
    out = [0.0] * k
    for w in range(2 ** k):
        p = 1.0
        for j in range(k):
            p *= values[j] if (w >> j) & 1 else 1 - values[j]
        delivered = min(w, vocab - 1)
        for j in range(k):
            out[j] += p * ((delivered >> j) & 1)
    return out


@pytest.mark.parametrize("name", GAMES)
def test_hearing_expected_is_the_expected_delivered_word(name):
    game = ps.make_game(name, engine="torch", hearing="expected")
    sent_rule = ps.make_game(name, engine="torch")
    batch = game.reset(6, torch.Generator().manual_seed(0))
    vocab = 3 if name == "mpe-speaker-listener" else 10
    speaker = {1: 0} if name == "mpe-speaker-listener" else {0: 1, 1: 0}  # listener: speaker
    sent = torch.rand(6, 2, game.message_bits, generator=torch.Generator().manual_seed(1))
    sent[:3] = sent[:3].round()  # exact bits in the first three episodes
    heard = game.receive(batch, 1, sent.requires_grad_())
    for e in range(6):
        for listener, s in speaker.items():
            want = _naive_expected_heard(sent[e, s].tolist(), vocab)
            assert heard[e, listener].tolist() == pytest.approx(want, abs=1e-6)
    # on exact bits it is the default rule (the word the environment delivers)
    assert torch.equal(heard[:3], sent_rule.receive(batch, 1, sent)[:3])
    heard.sum().backward()  # DIAL's gradient crosses the channel
    assert sent.grad[:, list(speaker.values())].abs().sum() > 0


def test_hearing_expected_by_hand_on_speaker_listener():
    # 3 words in 2 bits: pattern 11 is delivered as word 2 (bits 01), so the expected bits
    # of (b0, b1) are (b0 (1 - b1), b1)
    game = ps.make_game("mpe-speaker-listener", engine="torch", hearing="expected")
    batch = game.reset(2, torch.Generator().manual_seed(0))
    sent = torch.tensor([[[1.0, 1.0], [0.0, 0.0]], [[0.6, 0.7], [0.0, 0.0]]])
    heard = game.receive(batch, 1, sent)[:, 1]
    assert heard.flatten().tolist() == pytest.approx([0.0, 1.0, 0.6 * 0.3, 0.7])
    assert torch.equal(game.receive(batch, 0, sent), torch.zeros(2, 2, 2))


def test_a_run_with_hearing_expected_keeps_it(tmp_path):
    config = ps.TrainConfig(game="mpe-speaker-listener", method="ppo",
                            game_params={"engine": "torch", "hearing": "expected"},
                            epochs=2, batch_size=4, eval_every=2, eval_episodes=4, hidden=8)
    ps.train(config, str(tmp_path / "run"), quiet=True)
    ckpt = ps.load_checkpoint(str(tmp_path / "run" / "checkpoint.pt"))
    assert ckpt.game.hearing == "expected"
    training = ps.evaluate(ckpt, episodes=8, seed=1, channel="training")
    assert np.isfinite(training["mean_reward"])


def test_an_unknown_hearing_rule_is_a_one_line_error():
    with pytest.raises(ps.ProtocolscopeError, match="hearing must be one of sent, expected, "
                                                    "got 'soft'"):
        ps.make_game("mpe-speaker-listener", engine="torch", hearing="soft")


def test_the_torch_world_never_imports_mpe2():
    tree = ast.parse(Path(mpe_torch.__file__).read_text())
    imported = {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import)
                for alias in node.names}
    imported |= {node.module or "" for node in ast.walk(tree)
                 if isinstance(node, ast.ImportFrom)}
    assert not any(name.split(".")[0] in ("mpe2", "pettingzoo", "gymnasium", "numpy")
                   for name in imported), imported


def test_the_torch_engine_works_without_mpe2(monkeypatch):
    for module in [m for m in sys.modules if m == "mpe2" or m.startswith("mpe2.")]:
        monkeypatch.delitem(sys.modules, module)
    monkeypatch.setitem(sys.modules, "mpe2", None)  # import mpe2 now fails
    assert importlib.util.find_spec("mpe2") is None
    for cls in (MPESpeakerListener, MPEReference):
        assert cls.available(engine="torch") and not cls.available()
        with pytest.raises(ps.ProtocolscopeError, match=r"pip install 'protocolscope\[mpe\]'"):
            ps.make_game(cls.name)
        game = ps.make_game(cls.name, engine="torch", speaker="scripted")
        batch = game.reset(3, torch.Generator().manual_seed(0))
        for t in range(game.n_steps):
            game.observe(batch, t)
            game.receive(batch, t, None)
            reward, terminal = game.step(batch, t, torch.zeros(3, 2, dtype=torch.long))
        assert terminal.all() and batch.done.all()
