"""Episodes from any trainer: ``from_arrays``, the versioned .npz schema, routing and features."""

import json

import numpy as np
import pytest
import torch

from protocolscope.episodes import ARRAYS, EPISODES_FORMAT_VERSION, Episodes
from protocolscope.errors import ProtocolscopeError
from protocolscope.games import make_game, registered_game
from protocolscope.games.describe import derived_views


def _probe_routing(game, batch) -> np.ndarray:
    """(B, T, n) sender of what each agent receives, found by sending a one-hot message
    through ``game.receive`` (which is linear in what was sent)."""
    b, n, bits = batch.size, game.n_agents, game.message_bits
    routing = np.full((b, game.n_steps, n), -1, dtype=np.int64)
    for t in range(1, game.n_steps):
        for sender in range(n):
            sent = torch.zeros(b, n, bits)
            sent[:, sender] = 1.0
            heard = game.receive(batch, t, sent).numpy().any(axis=-1)  # (B, n)
            routing[:, t][heard] = sender
    return routing


def _record_state(game, batch) -> dict[str, np.ndarray]:
    return {k: v.numpy() for k, v in game.record_state(batch).items()}


@pytest.mark.parametrize("name", ["switch", "multi-step", "colour-digit", "parity"])
def test_builtin_routing_matches_the_game_engine(name):
    game = make_game(name)
    batch = game.reset(64, torch.Generator().manual_seed(3), split="test")
    e, t, n = 64, game.n_steps, game.n_agents
    episodes = Episodes(
        game=name, game_options=game.config(), method="scripted",
        actions=np.zeros((e, t, n), dtype=np.int64),
        messages=np.ones((e, t, n, game.message_bits), dtype=np.uint8),
        messages_raw=np.ones((e, t, n, game.message_bits), dtype=np.float32),
        received=np.zeros((e, t, n, game.message_bits), dtype=np.float32),
        q_values=np.zeros((e, t, n, game.n_actions), dtype=np.float32),
        rewards=np.zeros((e, t), dtype=np.float32), alive=np.ones((e, t), dtype=bool),
        state=_record_state(game, batch))
    assert np.array_equal(episodes.received_from, _probe_routing(game, batch))


def test_switch_features_from_the_hidden_state():
    room = np.array([[0, 1, 0, 2]])
    visited = np.maximum.accumulate(room[..., None] == np.arange(3), axis=1)
    ep = Episodes(game="switch", game_options={}, method="scripted",
                  actions=np.zeros((1, 4, 3), dtype=np.int64),
                  messages=np.zeros((1, 4, 3, 1), dtype=np.uint8),
                  messages_raw=np.zeros((1, 4, 3, 1), dtype=np.float32),
                  received=np.zeros((1, 4, 3, 1), dtype=np.float32),
                  q_values=np.zeros((1, 4, 3, 2), dtype=np.float32),
                  rewards=np.zeros((1, 4), dtype=np.float32), alive=np.ones((1, 4), dtype=bool),
                  state={"in_room": room, "visited": visited})
    assert ep.features["n_visited"][0, :, 0].tolist() == [1, 2, 2, 3]
    assert ep.features["visited_before"][0, :, 0].tolist() == [0, 1, 1, 1]
    assert ep.features["visited_before"][0, :, 2].tolist() == [0, 0, 0, 0]
    assert ep.features["day"][0, :, 1].tolist() == [1, 2, 3, 4]
    assert ep.received_from[0].tolist() == [[-1, -1, -1], [-1, 0, -1], [1, -1, -1],
                                            [-1, -1, 0]]


def _hand_record(e=40, seed=0) -> Episodes:
    """Speaker 0 names its colour (0..2) with symbol colour + 1; listener 1 (who does not
    see the colour: -1) copies it."""
    rng = np.random.default_rng(seed)
    colour = rng.integers(0, 3, e)
    messages = np.zeros((e, 2, 2), dtype=np.int64)
    messages[:, 0, 0] = colour + 1
    actions = np.zeros((e, 2, 2), dtype=np.int64)
    actions[:, 1, 1] = colour
    routing = np.full((e, 2, 2), -1)
    routing[:, 1, 1] = 0
    return Episodes.from_arrays(messages, actions=actions, rewards=np.ones(e),
                                received_from=routing, features={"colour": np.stack(
                                    [colour, np.full(e, -1)], axis=1)}, vocab_size=4)


def test_from_arrays_fills_in_and_routes():
    ep = _hand_record()
    assert ep.game == "external" and ep.messages.shape == (40, 2, 2, 1)
    assert ep.messages.dtype == np.uint8 and ep.vocab_size == 4 and ep.message_length == 1
    assert ep.features["colour"].shape == (40, 2, 2)  # (E, n) broadcast over steps
    # received is derived from the routing: the listener hears colour + 1 at step 1
    assert np.array_equal(ep.received[:, 1, 1, 0], ep.messages[:, 0, 0, 0])
    assert not ep.received[:, :, 0].any()
    # a per-episode reward lands on the last alive step
    assert ep.rewards[:, 1].tolist() == [1.0] * 40 and not ep.rewards[:, 0].any()
    assert ep.missing == () and ep.q_values.shape == (40, 2, 2, 0)
    used = ep.heard_messages()
    assert used[:, 0, 0].all() and used.sum() == 40


def test_speaker_listener_is_the_same_record():
    rng = np.random.default_rng(0)
    colour = rng.integers(0, 3, 40)
    ep = Episodes.speaker_listener(colour + 1, listener_actions=colour,
                                   features={"colour": colour}, rewards=np.ones(40),
                                   vocab_size=4)
    ref = _hand_record()
    for name in ARRAYS:
        assert np.array_equal(getattr(ep, name), getattr(ref, name)), name
    assert np.array_equal(ep.received_from, ref.received_from)
    assert np.array_equal(ep.features["colour"], ref.features["colour"])


def test_missing_arrays_are_listed_and_refused_by_analyses():
    ep = Episodes.from_arrays(np.zeros((5, 3, 2, 2), dtype=int))
    assert set(ep.missing) == {"actions", "rewards"} and ep.received_from is None
    with pytest.raises(ProtocolscopeError, match="no received_from"):
        ep.heard_messages()
    with pytest.raises(ProtocolscopeError, match="no actions"):
        ep.require_arrays("actions")


def test_real_valued_messages_are_thresholded():
    raw = np.array([-1.5, 0.3, 2.0, -0.2]).reshape(4, 1, 1, 1)
    ep = Episodes.from_arrays(raw)
    assert ep.messages[:, 0, 0, 0].tolist() == [0, 1, 1, 0]
    assert np.allclose(ep.messages_raw[:, 0, 0, 0], raw.ravel())


@pytest.mark.parametrize("kwargs,match", [
    ({"messages": np.zeros((3, 2))}, "messages must be"),
    ({"messages": -np.ones((3, 2, 2), dtype=int)}, ">= 0"),
    ({"messages": np.zeros((3, 2, 2), dtype=int), "actions": np.zeros((3, 2))}, "actions must"),
    ({"messages": np.zeros((3, 2, 2), dtype=int), "received_from": np.full((3, 2, 2), 5)},
     "received_from must be -1 or"),
    ({"messages": np.zeros((3, 2, 2), dtype=int), "received_from": np.zeros((3, 2, 2))},
     "at step 0"),
    ({"messages": np.zeros((3, 2, 2), dtype=int), "features": {"x": np.zeros((3, 7))}},
     "feature 'x'"),
    ({"messages": np.full((3, 2, 2), 7), "vocab_size": 4}, "vocab_size"),
])
def test_from_arrays_refuses_bad_input(kwargs, match):
    with pytest.raises(ProtocolscopeError, match=match):
        Episodes.from_arrays(**kwargs)


def test_npz_round_trip_is_versioned(tmp_path):
    ep = _hand_record()
    ep.save(tmp_path / "r.npz")
    with np.load(tmp_path / "r.npz") as data:
        header = json.loads(str(data["header"]))
    assert header["format_version"] == EPISODES_FORMAT_VERSION == 2
    assert header["feature_keys"] == ["colour"]
    back = Episodes.load(tmp_path / "r.npz")
    for name in ARRAYS:
        assert np.array_equal(getattr(ep, name), getattr(back, name)), name
    assert np.array_equal(back.received_from, ep.received_from)
    assert np.array_equal(back.features["colour"], ep.features["colour"])
    assert back.vocab_size == 4


def test_plain_npz_without_header(tmp_path):
    e = 6
    np.savez(tmp_path / "plain.npz", messages=np.ones((e, 2, 2, 3), dtype=np.int32),
             actions=np.zeros((e, 2, 2), dtype=np.int32), feature_shape=np.zeros((e, 2)))
    ep = Episodes.load(tmp_path / "plain.npz")
    assert ep.game == "external" and ep.message_length == 3 and "shape" in ep.features
    np.savez(tmp_path / "odd.npz", messages=np.ones((e, 2, 2)), oops=np.zeros(3))
    with pytest.raises(ProtocolscopeError, match="unknown arrays oops"):
        Episodes.load(tmp_path / "odd.npz")


def test_version_1_files_still_load(tmp_path):
    """A file written before schema 2 (no routing, no features) gets both derived."""
    game = make_game("colour-digit")
    batch = game.reset(8, torch.Generator().manual_seed(0), split="test")
    state = _record_state(game, batch)
    arrays = {"actions": np.zeros((8, 2, 2), dtype=np.int64),
              "messages": np.zeros((8, 2, 2, 1), dtype=np.uint8),
              "messages_raw": np.zeros((8, 2, 2, 1), dtype=np.float32),
              "received": np.zeros((8, 2, 2, 1), dtype=np.float32),
              "q_values": np.zeros((8, 2, 2, 4), dtype=np.float32),
              "rewards": np.zeros((8, 2), dtype=np.float32), "alive": np.ones((8, 2), bool)}
    header = {"format": "protocolscope-episodes", "game": "colour-digit", "method": "dial",
              "game_options": {}, "meta": {}, "state_keys": sorted(state)}
    np.savez(tmp_path / "v1.npz", header=np.array(json.dumps(header)), **arrays,
             **{f"state_{k}": v for k, v in state.items()})
    ep = Episodes.load(tmp_path / "v1.npz")
    assert np.array_equal(ep.features["digit"][:, 0], state["digits"])
    assert ep.received_from[:, 1].tolist() == [[1, 0]] * 8
    assert derived_views(registered_game(ep), ep)[1].shape == (8, 2, 2)


@pytest.mark.parametrize("name", ["switch", "multi-step", "colour-digit", "parity"])
def test_recorded_views_match_the_derived_ones(name):
    """What the rollout records (Game.heard, Game.features of the recorded state) equals
    what the game derives from the hidden state alone (old files, hand-built records)."""
    from protocolscope import TrainConfig, train
    from protocolscope.execution.play import sample_episodes

    cfg = TrainConfig(game=name, hidden=8, batch_size=4, epochs=1, eval_every=1,
                      eval_episodes=4)
    ep = sample_episodes(train(cfg, quiet=True).checkpoint, n_episodes=64, seed=2)
    features, routing = derived_views(registered_game(ep), ep)
    assert np.array_equal(ep.received_from, routing)
    assert sorted(ep.features) == sorted(features)
    for key, value in features.items():
        assert np.array_equal(ep.features[key], value), key
    specs = [s["name"] for s in ep.meta["feature_specs"]]
    assert set(specs) == set(ep.features) and ep.meaning == specs[0]
