"""The MPE games (protocolscope/games/mpe.py) against the original mpe2 environments:
the same episodes, the word in the environment's step, PettingZoo's API test on the
wrapped game, the references, and trained agents playing the unwrapped environment with
the returns of evaluation."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

pytest.importorskip("mpe2", reason="the MPE games need mpe2: pip install 'protocolscope[mpe]'")

from mpe2 import simple_reference_v3, simple_speaker_listener_v4  # noqa: E402
from pettingzoo.test import parallel_api_test  # noqa: E402

import protocolscope as ps  # noqa: E402
from protocolscope.games.mpe import REFERENCE_DEFAULTS, reference_returns  # noqa: E402
from protocolscope.interop.pettingzoo_env import parallel_env  # noqa: E402
from protocolscope.interop.unwrapped import play_unwrapped  # noqa: E402


def test_the_games_declare_the_environments():
    sl, ref = ps.make_game("mpe-speaker-listener"), ps.make_game("mpe-reference")
    # speaker-listener: speaker 1 move x 3 words, listener 5 moves; 3 words in 2 bits;
    # the listener's 11 observations less its 3 heard ones
    assert (sl.n_agents, sl.n_actions, sl.message_bits, sl.obs_shape, sl.moves) == (
        2, 5, 2, (8,), [1, 5])
    # reference: 50 = 5 moves x 10 words each; 10 words in 4 bits; 21 - 10 observations
    assert (ref.n_actions, ref.message_bits, ref.obs_shape, ref.moves) == (5, 4, (11,), [5, 5])
    assert ref.env_actions(torch.tensor([[3, 0]]), torch.tensor(
        [[[1.0, 1.0, 1.0, 0.0], [1.0, 1.0, 1.0, 1.0]]])).tolist() == [[3 + 5 * 7, 5 * 9]]


def test_each_copy_is_the_original_environment_with_its_seed():
    game = ps.make_game("mpe-speaker-listener")
    batch = game.reset(3, torch.Generator().manual_seed(5), split="test")
    env = simple_speaker_listener_v4.parallel_env()
    for i, seed in enumerate(batch.state["seed"].tolist()):
        assert seed % 2 == 1  # test episodes have odd seeds
        obs, _ = env.reset(seed=seed)
        assert np.array_equal(batch.state["raw"][i, 0, :3].numpy(), obs["speaker_0"])
        assert np.array_equal(batch.state["raw"][i, 1].numpy(), obs["listener_0"])
        goal = env.unwrapped.world.landmarks.index(env.unwrapped.world.agents[0].goal_b)
        assert batch.state["goal"][i].tolist() == [goal, -1]
        assert batch.state["target"][i].tolist() == [-1, goal]
    state = {k: v.numpy() for k, v in game.record_state(batch).items()}
    features = game.features(state, (3, game.n_steps, 2))
    assert [spec.name for spec in game.feature_specs()] == ["goal", "target", "step"]
    assert np.array_equal(features["goal"][:, 7], batch.state["goal"].numpy())
    assert features["step"][2, 7].tolist() == [7, 7]
    again = game.reset(3, torch.Generator().manual_seed(5), split="test")
    assert torch.equal(again.state["raw"], batch.state["raw"])


def test_steps_are_the_environments_own_with_the_word_written_in():
    game = ps.make_game("mpe-reference")
    batch = game.reset(2, torch.Generator().manual_seed(0))
    envs = [simple_reference_v3.parallel_env() for _ in range(2)]
    for env, seed in zip(envs, batch.state["seed"].tolist(), strict=True):
        env.reset(seed=seed)
    gen = torch.Generator().manual_seed(1)
    for t in range(game.n_steps):
        moves = torch.randint(0, 5, (2, 2), generator=gen)
        bits = torch.randint(0, 2, (2, 2, 4), generator=gen).float()
        reward, terminal = game.step(batch, t, moves, bits)
        words = (bits * torch.tensor([1.0, 2, 4, 8])).sum(-1).long().clamp(max=9)
        for i, env in enumerate(envs):
            act = {f"agent_{a}": int(moves[i, a] + 5 * words[i, a]) for a in range(2)}
            obs, rewards, _, truncs, _ = env.step(act)
            for a in range(2):
                assert np.array_equal(batch.state["raw"][i, a].numpy(), obs[f"agent_{a}"])
            shift = -game.reference_low / game.n_steps
            assert reward[i].item() == pytest.approx(np.mean(list(rewards.values())) + shift,
                                                     abs=1e-4)
            assert bool(terminal[i]) == all(truncs.values())
    assert batch.done.all()


def test_parallel_api_test_passes_on_the_wrapped_game():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        parallel_api_test(parallel_env("mpe-speaker-listener"), num_cycles=60)


def test_the_references_are_the_stored_ones():
    game = ps.make_game("mpe-speaker-listener")
    low, high = reference_returns(game, episodes=100, seed=0)
    stored_low, stored_high = REFERENCE_DEFAULTS[("mpe-speaker-listener", 25)]
    # the stored figures are the means of 1,000 episodes of the same seed; 4 standard errors
    assert abs(low.mean - stored_low) < 4 * low.std / 10
    assert abs(high.mean - stored_high) < 4 * high.std / 10
    assert high.mean > low.mean + 3


@pytest.mark.parametrize("method", ["dial", "rial"])
def test_trained_agents_play_the_unwrapped_environment_as_evaluated(tmp_path, method):
    config = ps.TrainConfig(game="mpe-speaker-listener", method=method, epochs=2,
                            batch_size=4, hidden=16, eval_every=2, eval_episodes=4)
    result = ps.train(config, str(tmp_path / method), quiet=True)
    ckpt = ps.load_checkpoint(str(tmp_path / method / "checkpoint.pt"))
    evaluated = ps.evaluate(ckpt, episodes=12, seed=3)
    played = play_unwrapped(ckpt, n_episodes=12, seed=3)
    assert played["mean_reward"] == pytest.approx(evaluated["mean_reward"], abs=1e-4)
    assert played["normalised_reward"] == pytest.approx(evaluated["normalised_reward"],
                                                        abs=1e-4)
    assert result is not None


def test_a_scripted_speaker_names_the_goal_whatever_the_network_sends():
    game = ps.make_game("mpe-reference", speaker="scripted")
    learned = ps.make_game("mpe-reference")
    assert game.scripted_speakers and not learned.scripted_speakers
    assert (game.reference_low, game.reference_high) == (learned.reference_low,
                                                         learned.reference_high)
    batch = game.reset(5, torch.Generator().manual_seed(2), split="test")
    goals = batch.state["goal"]  # each agent sees its partner's goal: it names that one
    gen = torch.Generator().manual_seed(0)
    for t in range(4):
        sent = torch.rand(5, 2, game.message_bits, generator=gen)
        heard = game.receive(batch, t, sent)
        if t == 0:
            assert torch.equal(heard, torch.zeros_like(heard))
        else:  # agent r hears its partner's word: the landmark the partner sees
            want = ((goals.flip(1).unsqueeze(-1) >> torch.arange(game.message_bits)) & 1)
            assert torch.equal(heard, want.float())
        game.step(batch, t, torch.zeros(5, 2, dtype=torch.long), sent.round())
        assert torch.equal(batch.state["words"][:, t], goals)


def test_a_scripted_speaker_is_the_high_reference_speaker():
    # the high reference's listeners on the scripted game get its return whatever word
    # reference_returns writes: the low reference's word 0 is overruled by the script
    game = ps.make_game("mpe-speaker-listener", speaker="scripted")
    _, high = reference_returns(ps.make_game("mpe-speaker-listener"), episodes=20, seed=4)
    low_on_scripted, high_on_scripted = reference_returns(game, episodes=20, seed=4)
    assert torch.allclose(high_on_scripted.returns, high.returns)
    # the low reference's movers still go to the centroid: another return
    assert not torch.allclose(low_on_scripted.returns, high.returns)


def test_a_scripted_speaker_plays_the_unwrapped_environment_as_evaluated(tmp_path):
    config = ps.TrainConfig(game="mpe-speaker-listener", method="dial", epochs=2,
                            batch_size=4, hidden=16, eval_every=2, eval_episodes=4,
                            game_params={"speaker": "scripted"})
    ps.train(config, str(tmp_path / "run"), quiet=True)
    ckpt = ps.load_checkpoint(str(tmp_path / "run" / "checkpoint.pt"))
    assert ckpt.game.scripted_speakers
    evaluated = ps.evaluate(ckpt, episodes=12, seed=3)
    played = play_unwrapped(ckpt, n_episodes=12, seed=3)
    assert played["mean_reward"] == pytest.approx(evaluated["mean_reward"], abs=1e-4)


def test_an_unknown_speaker_is_a_one_line_error():
    with pytest.raises(ps.ProtocolscopeError, match="speaker must be one of learned, "
                                                    "scripted, got 'oracle'"):
        ps.make_game("mpe-speaker-listener", speaker="oracle")


def test_a_scripted_speakers_record_holds_the_words_it_said(tmp_path):
    from protocolscope.analysis import message_state_information
    from protocolscope.execution.play import sample_episodes

    config = ps.TrainConfig(game="mpe-speaker-listener", method="dial", epochs=1,
                            batch_size=4, hidden=16, eval_every=1, eval_episodes=4,
                            game_params={"speaker": "scripted"})
    ps.train(config, str(tmp_path / "run"), quiet=True)
    episodes = sample_episodes(ps.load_checkpoint(str(tmp_path / "run" / "checkpoint.pt")),
                               n_episodes=30, seed=1)
    goal = episodes.state["goal"][:, 0]
    said = (episodes.messages[:, :, 0] * np.array([1, 2])).sum(-1)  # (E, T) the words
    assert np.array_equal(said, np.broadcast_to(goal[:, None], said.shape))
    assert np.array_equal(episodes.messages_raw[:, :, 0], episodes.messages[:, :, 0])
    info = message_state_information(episodes)
    assert info.mi_bits == pytest.approx(info.state_entropy_bits, abs=1e-9)
