"""Protocol analyses on scripted episodes whose protocol is known: the switch decision tree,
the MNIST digit codes, the activation histograms and the message-state information."""

from __future__ import annotations

import math

import numpy as np
import pytest
from matplotlib.figure import Figure

from protocolscope.analysis import (
    activation_histogram,
    activation_separation,
    bimodality,
    code_ceiling,
    colour_digit_protocol,
    digit_code_table,
    fit_switch_tree,
    map_decoder_accuracy,
    message_state_information,
    play_switch_policy,
    plot_activation_histograms,
    plugin_mutual_information,
    switch_decisions,
    switch_features,
    three_prisoner_protocol,
)
from protocolscope.episodes import Episodes
from protocolscope.errors import ProtocolscopeError
from protocolscope.games.colour_digit import colour_digit_value

# --- building episodes by hand --------------------------------------------------------------


def _two_agent_episodes(
    game: str,
    sent: np.ndarray,
    state: dict[str, np.ndarray],
    raw: np.ndarray | None = None,
) -> Episodes:
    """Episodes of a two-agent game in which agent 0 sends ``sent`` (E, T, bits), agent 1
    zeros.  ``raw`` (E, T, 2, bits) replaces ``messages_raw``."""
    e, t, bits = sent.shape
    messages = np.zeros((e, t, 2, bits), dtype=np.uint8)
    messages[:, :, 0] = sent
    received = np.flip(messages, axis=2).astype(np.float32)
    received = np.concatenate([np.zeros_like(received[:, :1]), received[:, :-1]], axis=1)
    n_actions = 10 if game == "multi-step" else 2
    return Episodes(
        game=game,
        game_options={"n_steps": t, "message_bits": bits},
        method="scripted",
        actions=np.zeros((e, t, 2), dtype=np.int64),
        messages=messages,
        messages_raw=messages.astype(np.float32) if raw is None else raw.astype(np.float32),
        received=received,
        q_values=np.zeros((e, t, 2, n_actions), dtype=np.float32),
        rewards=np.zeros((e, t), dtype=np.float32),
        alive=np.ones((e, t), dtype=bool),
        state=state,
    )


def _binary_code(digits: np.ndarray, steps: int) -> np.ndarray:
    """(E, steps + 1, 1): bit ``s`` of the digit on step ``s``; the last step sends 1."""
    bits = (digits[:, None] >> np.arange(steps)) & 1
    return np.concatenate([bits, np.ones((len(digits), 1), dtype=int)], axis=1)[..., None]


def _digits(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 10, size=(n, 2))


@pytest.fixture(scope="module")
def switch3() -> Episodes:
    return play_switch_policy(three_prisoner_protocol, n_agents=3, n_episodes=1500, seed=1)


def _counting_policy_n4(features: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """A deterministic (not optimal) n = 4 policy: Tell on a third visit from day 5; the
    bulb says whether the visitor had been in the room before."""
    tell = (features["prior_visits"] >= 2) & (features["day"] >= 5)
    return tell, features["visited_before"]


# --- the switch decision tree ---------------------------------------------------------------


def test_switch_features_of_a_hand_written_episode() -> None:
    room = np.array([[0, 1, 0, 0, 2]])
    bulb = np.array([[0.0, 0.0, 1.0, 0.0, 1.0]])
    f = switch_features(room, bulb, n_agents=3)
    np.testing.assert_array_equal(f["day"][0], [1, 2, 3, 4, 5])
    np.testing.assert_array_equal(f["prior_visits"][0], [0, 0, 1, 2, 0])
    np.testing.assert_array_equal(f["visited_before"][0], [0, 0, 1, 1, 0])
    np.testing.assert_array_equal(f["last_visit_day"][0], [0, 0, 1, 3, 0])
    np.testing.assert_array_equal(f["bulb_seen_last_visit"][0], [-1, -1, 0, 1, -1])


def test_three_prisoner_protocol_is_optimal(switch3: Episodes) -> None:
    room = switch3.state["in_room"]
    everyone = (room[..., None] == np.arange(3)).any(axis=1).all(axis=1)
    # it says Tell exactly on the day the third prisoner arrives: never wrong, never late
    np.testing.assert_array_equal(switch3.episode_reward, everyone.astype(np.float32))
    assert switch3.episode_reward.mean() == pytest.approx(switch3.meta["oracle_reward"], abs=0.04)


def test_switch_tree_reproduces_the_three_prisoner_protocol(switch3: Episodes) -> None:
    result = fit_switch_tree(switch3)
    assert result.fidelity == 1.0
    assert result.train_fidelity == 1.0
    assert result.class_names == ("None/Off", "None/On", "Tell")
    assert result.n_decisions == int(switch3.alive.sum())
    assert 0 < result.n_held_out < result.n_decisions
    assert sum(result.class_counts.values()) == result.n_decisions
    assert "day <= 1.50" in result.text and "bulb" in result.text
    assert "visited_before" in result.text or "prior_visits" in result.text
    assert result.tree.get_depth() == 3  # day, then visited before, then the bulb
    # the last day's bulb, which nobody sees, can be left out of the classes
    ignored = fit_switch_tree(switch3, ignore_unreceived_bulb=True)
    assert "None" in ignored.class_names and ignored.fidelity == 1.0


def test_switch_tree_for_four_prisoners() -> None:
    episodes = play_switch_policy(_counting_policy_n4, n_agents=4, n_episodes=600, seed=2)
    assert episodes.n_steps == 10 and episodes.n_agents == 4
    result = fit_switch_tree(episodes, seed=3)
    assert result.fidelity == 1.0
    assert "prior_visits" in result.text and "day" in result.text
    x, y, episode, names = switch_decisions(episodes)
    assert x.shape == (len(y), len(names)) and episode.max() < 600
    assert set(y) <= {"Tell", "None/On", "None/Off"}


def test_switch_tree_depth_limit_and_options(switch3: Episodes) -> None:
    stump = fit_switch_tree(switch3, max_depth=1)
    assert stump.tree.get_depth() == 1 and stump.fidelity < 1.0
    on_train = fit_switch_tree(switch3, test_fraction=0.0)
    assert on_train.n_held_out == 0 and on_train.fidelity == on_train.train_fidelity
    picked = fit_switch_tree(switch3, features=("day", "bulb", "last_visit_day"))
    assert picked.feature_names == ("day", "bulb", "last_visit_day")
    assert picked.fidelity == 1.0  # last_visit_day > 0 says "has been here before"
    with pytest.raises(ProtocolscopeError, match="test_fraction"):
        fit_switch_tree(switch3, test_fraction=1.0)
    with pytest.raises(ProtocolscopeError, match="unknown switch feature"):
        fit_switch_tree(switch3, features=("visitors_so_far",))


def test_switch_tree_plot(switch3: Episodes) -> None:
    result = fit_switch_tree(switch3)
    fig = result.plot()
    assert isinstance(fig, Figure) and len(fig.axes) == 1
    other = Figure()
    ax = other.add_subplot()
    assert result.plot(ax=ax) is other


def test_switch_analyses_refuse_other_games() -> None:
    episodes = _two_agent_episodes("multi-step", np.zeros((4, 5, 1)), {"digits": _digits(4)})
    with pytest.raises(ProtocolscopeError, match="'switch'"):
        fit_switch_tree(episodes)


# --- digit codes --------------------------------------------------------------------------


def test_digit_code_table_of_a_binary_code() -> None:
    digits = _digits(800)
    episodes = _two_agent_episodes("multi-step", _binary_code(digits[:, 0], 4),
                                   {"digits": digits})
    code = digit_code_table(episodes)
    expected = ((np.arange(10)[:, None] >> np.arange(4)) & 1).astype(float)
    np.testing.assert_array_equal(code.table, expected)  # the last step's bit is dropped
    assert code.table.shape == (10, 4)
    np.testing.assert_array_equal(code.counts, np.bincount(digits[:, 0], minlength=10))
    assert code.decoding_accuracy == 1.0 and code.held_out_accuracy == 1.0
    assert code.chance == pytest.approx(code.counts.max() / 800)
    assert code.codebook[6] == "0110" and code.n_code_words == 10
    assert code.column_labels() == ["t1", "t2", "t3", "t4"]
    assert isinstance(code.plot(), Figure)


def test_code_ceiling_bounds_every_decoder_and_is_reached() -> None:
    assert [code_ceiling(b) for b in range(6)] == pytest.approx([0.1, 0.2, 0.4, 0.8, 1.0, 1.0])
    assert code_ceiling(1, [0.5, 0.3, 0.2]) == pytest.approx(0.8)
    assert code_ceiling(0, n_classes=4) == pytest.approx(0.25)
    rng = np.random.default_rng(0)
    digits = np.repeat(np.arange(10), 50)  # class-balanced, as the MNIST splits
    for bits in (1, 2, 3):
        # the best code: a word of its own for each of 2**bits - 1 digits, one for the rest
        best = np.minimum(digits, 2**bits - 1)
        assert map_decoder_accuracy(best, digits) == pytest.approx(code_ceiling(bits))
        for _ in range(20):  # and no other code of that many words does better
            words = rng.integers(0, 2**bits, size=10)[digits]
            assert map_decoder_accuracy(words, digits) <= code_ceiling(bits) + 1e-12
    for bad in (dict(n_bits=-1), dict(n_bits=1.5), dict(n_bits=1, class_probs=[0.5, 0.6]),
                dict(n_bits=1, n_classes=0)):
        with pytest.raises(ProtocolscopeError):
            code_ceiling(**bad)


def test_digit_code_table_of_several_bits_and_of_colour_digit() -> None:
    digits = _digits(300, seed=1)
    four = ((digits[:, 0, None] >> np.arange(4)) & 1)[:, None, :]  # one step of 4 bits
    sent = np.concatenate([four, np.zeros_like(four)], axis=1)
    code = digit_code_table(_two_agent_episodes("multi-step", sent, {"digits": digits}))
    assert code.table.shape == (10, 4) and code.decoding_accuracy == 1.0
    assert code.column_labels()[:2] == ["t1.b0", "t1.b1"]
    # a colour-digit sender of parity: the best decoder names the parity, about 1/5 of digits
    parity = (digits[:, 0] % 2)[:, None, None] * np.ones((1, 2, 1), dtype=int)
    state = {"digits": digits, "colours": np.zeros_like(digits)}
    code = digit_code_table(_two_agent_episodes("colour-digit", parity, state))
    assert code.table.shape == (10, 1) and code.n_code_words == 2
    np.testing.assert_array_equal(code.table[:, 0], np.arange(10) % 2)
    assert 0.15 < code.decoding_accuracy < 0.3
    with pytest.raises(ProtocolscopeError, match="agent"):
        digit_code_table(_two_agent_episodes("multi-step", sent, {"digits": digits}), agent=2)


@pytest.mark.parametrize(
    ("code", "verdict"),
    [("parity", "parity"), ("colour", "colour"), ("both", "both"), ("random", "none")],
)
def test_colour_digit_protocol_verdicts(code: str, verdict: str) -> None:
    rng = np.random.default_rng(4)
    n = 1000
    digits, colours = _digits(n, seed=5), rng.integers(0, 2, size=(n, 2))
    parity, colour = digits[:, 0] % 2, colours[:, 0]
    first = {"parity": parity[:, None], "colour": colour[:, None],
             "both": np.stack([parity, colour], axis=1),
             "random": rng.integers(0, 2, size=(n, 1))}[code]
    sent = np.stack([first, np.zeros_like(first)], axis=1)  # (E, 2 steps, bits)
    protocol = colour_digit_protocol(
        _two_agent_episodes("colour-digit", sent, {"digits": digits, "colours": colours}))
    assert protocol.verdict == verdict
    assert protocol.counts.sum() == n and protocol.table.shape == (2, 2, sent.shape[2])
    if code == "parity":
        np.testing.assert_array_equal(protocol.table[..., 0], [[0, 1], [0, 1]])
        assert protocol.parity_accuracy == 1.0 and protocol.colour_accuracy < 0.6
    if code == "random":
        assert abs(protocol.parity_accuracy - 0.5) < 0.06
        assert abs(protocol.colour_accuracy - 0.5) < 0.06
    assert isinstance(protocol.plot(), Figure)


def test_colour_digit_protocol_reports_each_cells_activation() -> None:
    # a DIAL-like parity sender: m = +12 for odd, -12 for even, but (colour 0, even) at 0.4
    rng = np.random.default_rng(8)
    n = 800
    digits, colours = _digits(n, seed=9), rng.integers(0, 2, size=(n, 2))
    parity, colour = digits[:, 0] % 2, colours[:, 0]
    m = np.where(parity == 1, 12.0, -12.0)
    m[(colour == 0) & (parity == 0)] = 0.4
    raw = np.zeros((n, 2, 2, 1))
    raw[:, 0, 0, 0] = m
    sent = (raw[:, :, 0, :] > 0).astype(np.uint8)
    protocol = colour_digit_protocol(_two_agent_episodes(
        "colour-digit", sent, {"digits": digits, "colours": colours}, raw=raw))
    np.testing.assert_allclose(protocol.activation[..., 0], [[0.4, 12.0], [-12.0, 12.0]])
    # the cell at the threshold is sent as 1, like the odd digits: parity is 3/4 readable
    assert protocol.parity_accuracy == pytest.approx(1 - np.mean((colour == 0) & (parity == 0)))


def test_map_decoder_accuracy() -> None:
    assert map_decoder_accuracy([0, 0, 1, 1], [3, 3, 4, 5]) == 0.75
    assert map_decoder_accuracy([7, 7, 7, 7], [1, 1, 1, 2]) == 0.75


# --- activations --------------------------------------------------------------------------


def test_bimodality_separates_two_modes_from_one() -> None:
    rng = np.random.default_rng(6)
    two = np.concatenate([rng.normal(-7.0, 1.0, 1500), rng.normal(6.0, 1.5, 1500)])
    one = rng.normal(0.0, 1.0, 3000)
    assert bimodality(two) > 6.0
    assert bimodality(one) < 2.0
    assert bimodality(0.01 * two) == pytest.approx(bimodality(two), rel=1e-3)  # shape only
    assert bimodality(100.0 * one) < 2.0
    # measured against sigma = 2 channel noise, modes far from 0 stay apart, tiny ones merge
    assert bimodality(two, noise_sd=2.0) > 3.0
    assert bimodality(0.01 * two, noise_sd=2.0) < 0.1
    assert bimodality(np.full(10, 3.0)) == 0.0


def test_activation_histogram_counts_the_received_messages(switch3: Episodes) -> None:
    hist = activation_histogram(switch3, bins=20)
    assert hist.counts.sum() == hist.n_values == int(switch3.alive[:, 1:].sum())
    assert hist.edges.size == 21 and 0.0 < hist.fraction_positive < 1.0
    rng = np.random.default_rng(7)
    raw = rng.normal(0.0, 1.0, size=(50, 5, 2, 1))
    episodes = _two_agent_episodes("multi-step", np.zeros((50, 5, 1), dtype=int),
                                   {"digits": _digits(50)}, raw=raw)
    hist = activation_histogram(episodes, bins=10, range=(-10.0, 10.0))
    assert hist.counts.sum() == 50 * 4 * 2  # both agents, steps 0..3
    np.testing.assert_allclose(np.sort(hist.values), np.sort(raw[:, :4].reshape(-1)), rtol=1e-6)
    mask = switch3.heard_messages()
    assert mask.sum(axis=2).max() == 1  # one sender a day: the agent in the room


def test_plot_activation_histograms(switch3: Episodes) -> None:
    rng = np.random.default_rng(8)
    raw = rng.normal(0.0, 1.0, size=(40, 5, 2, 1))
    centred = _two_agent_episodes("multi-step", np.zeros((40, 5, 1), dtype=int),
                                  {"digits": _digits(40)}, raw=raw)
    fig = plot_activation_histograms({"centred": centred, "switch": switch3}, bins=15)
    assert isinstance(fig, Figure) and len(fig.axes) == 2


# --- information --------------------------------------------------------------------------


def test_information_of_a_deterministic_digit_code() -> None:
    digits = _digits(4000, seed=9)
    episodes = _two_agent_episodes("multi-step", _binary_code(digits[:, 0], 4),
                                   {"digits": digits})
    info = message_state_information(episodes)
    assert info.state == "digit" and info.n_messages == 10 and info.n_states == 10
    assert info.mi_bits == pytest.approx(info.state_entropy_bits, abs=1e-9)
    assert info.mi_bits == pytest.approx(math.log2(10), abs=0.02)
    assert 0.0 < info.baseline_mean_bits < 0.05
    assert info.excess_bits > 3.2 and info.shuffled_bits.shape == (20,)
    parity = message_state_information(episodes, state="parity")
    assert parity.mi_bits == pytest.approx(1.0, abs=0.01)  # bit 0 of the code is the parity


def test_information_of_random_messages_is_at_the_baseline() -> None:
    digits = _digits(1000, seed=10)
    sent = np.random.default_rng(11).integers(0, 2, size=(1000, 5, 1))
    info = message_state_information(
        _two_agent_episodes("multi-step", sent, {"digits": digits}), n_shuffles=30)
    assert info.mi_bits > 0.0  # the plug-in bias
    assert abs(info.mi_bits - info.baseline_mean_bits) < 4 * info.baseline_std_bits + 0.01


def test_information_in_the_switch_and_colour_digit_games(switch3: Episodes) -> None:
    info = message_state_information(switch3)  # the bulb says whether 1 or 2 have visited
    assert info.state == "n_visited" and info.n_states == 2
    assert info.mi_bits == pytest.approx(info.state_entropy_bits, abs=1e-9)
    assert info.baseline_mean_bits < 0.01
    before = message_state_information(switch3, state="visited_before")
    assert before.mi_bits < info.mi_bits
    digits, colours = _digits(500, seed=12), np.random.default_rng(13).integers(0, 2, (500, 2))
    sent = np.stack([colours[:, :1], np.zeros((500, 1), dtype=int)], axis=1)
    episodes = _two_agent_episodes("colour-digit", sent, {"digits": digits, "colours": colours})
    assert message_state_information(episodes, state="colour").mi_bits == pytest.approx(
        1.0, abs=0.01)
    assert message_state_information(episodes, state="parity").excess_bits < 0.02
    with pytest.raises(ProtocolscopeError, match="state"):
        message_state_information(episodes, state="n_visited")


def test_plugin_mutual_information() -> None:
    x = np.array([0, 1, 0, 1, 0, 1, 0, 1])
    assert plugin_mutual_information(x, x) == pytest.approx(1.0)
    assert plugin_mutual_information(x, ["a", "a", "b", "b"] * 2) == pytest.approx(0.0)
    assert plugin_mutual_information(x, 1 - x) == pytest.approx(1.0)


def _best_joint_policy_value(sent0: str, sent1: str) -> float:
    """Brute force over every pair of deterministic policies (no separability assumed)."""
    import itertools

    import torch

    from protocolscope.games.colour_digit import colour_digit_reward

    worlds = torch.tensor(list(itertools.product((0, 1), repeat=4)))  # c0, p0, c1, p1
    colours, digits = worlds[:, [0, 2]], worlds[:, [1, 3]]
    keep = {"none": [], "colour": [0], "parity": [1], "both": [0, 1]}

    def info_index(agent: int, sent: str) -> torch.Tensor:
        partner = 1 - agent
        cols = [2 * agent, 2 * agent + 1] + [2 * partner + k for k in keep[sent]]
        bits = worlds[:, cols]
        return (bits * (2 ** torch.arange(len(cols)))).sum(1), 2 ** len(cols)

    (i0, n0), (i1, n1) = info_index(0, sent1), info_index(1, sent0)
    table0 = torch.tensor(list(itertools.product((0, 1), repeat=n0)))  # (P0, n0)
    table1 = torch.tensor(list(itertools.product((0, 1), repeat=n1)))
    a0 = table0[:, i0][:, None, :].expand(-1, len(table1), -1)  # (P0, P1, worlds)
    a1 = table1[:, i1][None, :, :].expand(len(table0), -1, -1)
    actions = torch.stack([a0, a1], dim=-1).reshape(-1, 2)
    rewards = colour_digit_reward(actions, colours.repeat(len(table0) * len(table1), 1),
                                  digits.repeat(len(table0) * len(table1), 1))
    return float(rewards.reshape(-1, len(worlds)).float().mean(1).max()) / 4.0


@pytest.mark.parametrize("sent0,sent1", [("parity", "colour"), ("colour", "none"),
                                         ("colour", "colour"), ("none", "none")])
def test_colour_digit_value_is_the_best_joint_policy(sent0: str, sent1: str) -> None:
    assert colour_digit_value(sent0, sent1) == pytest.approx(_best_joint_policy_value(sent0, sent1))


def test_colour_digit_value_table() -> None:
    # being told the partner's parity is worth 0.5, its colour 0.25 (module docstring)
    assert colour_digit_value("parity", "parity") == 1.0
    assert colour_digit_value("both", "both") == 1.0
    assert colour_digit_value("parity", "colour") == colour_digit_value("colour", "parity") == 0.75
    assert colour_digit_value("none", "none") == 0.0
    with pytest.raises(ProtocolscopeError, match="sent1 must be one of"):
        colour_digit_value("parity", "digit")


def test_the_game_describes_the_value_table_into_the_record() -> None:
    """A played Colour-Digit record carries the 16 values (``Game.record_facts``), so
    ``reveal_value`` reads them without the game; a record without them gives None."""
    from protocolscope.analysis import reveal_value
    from protocolscope.games import make_game
    from protocolscope.games.colour_digit import REVEALS
    from protocolscope.games.describe import describe_game

    meta = describe_game(make_game("colour-digit"))
    record = _two_agent_episodes("colour-digit", np.zeros((4, 2, 1), np.uint8),
                                 {"digits": np.zeros((4, 2), np.int64),
                                  "colours": np.zeros((4, 2), np.int64)})
    assert reveal_value(record, "parity", "parity") is None
    record.meta["facts"] = meta["facts"]
    for a in REVEALS:
        for b in REVEALS:
            assert reveal_value(record, a, b) == colour_digit_value(a, b)
    assert "facts" not in describe_game(make_game("switch"))


def test_an_information_result_is_a_metric_result_too() -> None:
    from protocolscope.analysis import MetricResult, message_state_information
    from tests.test_readable import _copying_parity_record

    info = message_state_information(_copying_parity_record(), "bit", n_shuffles=4)
    metric = info.as_metric()
    assert isinstance(metric, MetricResult) and metric.unit == "bits"
    assert (metric.value, metric.baseline_mean, metric.upper_bound) == (
        info.mi_bits, info.baseline_mean_bits, info.state_entropy_bits)
    assert metric.excess == pytest.approx(info.excess_bits)


def test_activation_separation_matches_a_naive_oracle() -> None:
    rng = np.random.default_rng(3)
    e, t, n = 40, 5, 2
    goal = np.broadcast_to(rng.integers(0, 3, size=(e, 1, 1)), (e, t, n)).copy()
    raw = rng.normal(0.0, 0.5, size=(e, t, n, 2)) + np.stack([goal, -goal], -1) * 0.3
    routing = np.full((e, t, n), -1)
    routing[:, 1:, 1] = 0  # agent 1 hears agent 0 from step 1: agent 0's steps 0..3 count
    episodes = Episodes.from_arrays(raw, received_from=routing, features={"goal": goal})
    sep = activation_separation(episodes, "goal")
    raw = np.asarray(episodes.messages_raw, dtype=np.float64)  # the record keeps float32
    by_value: dict[int, list[np.ndarray]] = {}
    for i in range(e):
        for s in range(t - 1):
            by_value.setdefault(int(goal[i, s, 0]), []).append(raw[i, s, 0])
    values = sorted(by_value)
    assert sep.values.tolist() == values
    assert sep.counts.tolist() == [len(by_value[v]) for v in values]
    everything = np.array([x for v in values for x in by_value[v]])
    grand = everything.mean(0)
    for i, v in enumerate(values):
        np.testing.assert_allclose(sep.means[i], np.mean(by_value[v], axis=0), rtol=1e-12)
    between = sum(len(by_value[v]) * (np.mean(by_value[v], 0) - grand) ** 2 for v in values)
    np.testing.assert_allclose(sep.eta_squared, between / ((everything - grand) ** 2).sum(0))
    within = sum(((np.array(by_value[v]) - np.mean(by_value[v], 0)) ** 2).sum(0)
                 for v in values)
    np.testing.assert_allclose(sep.within_sd, np.sqrt(within / (len(everything) - 3)))
    means = np.array([np.mean(by_value[v], 0) for v in values])
    assert sep.gap == pytest.approx(float((means.max(0) - means.min(0)).max()))
    assert "goal = 0" in str(sep) and "eta^2" in str(sep)


def test_activation_separation_of_ignored_and_of_perfect_meanings() -> None:
    e, t, n = 30, 3, 2
    goal = np.broadcast_to(np.arange(e)[:, None, None] % 3, (e, t, n)).copy()
    routing = np.full((e, t, n), -1)
    routing[:, 1:, 1] = 0
    flat = Episodes.from_arrays(np.full((e, t, n, 1), 0.7), received_from=routing,
                                features={"goal": goal})
    sep = activation_separation(flat, "goal")
    assert sep.eta_squared.tolist() == [0.0] and sep.gap == 0.0
    perfect = Episodes.from_arrays(goal[..., None] * 1.0 - 0.5, received_from=routing,
                                   features={"goal": goal})
    sep = activation_separation(perfect, "goal")
    assert sep.eta_squared[0] == pytest.approx(1.0) and sep.gap == pytest.approx(2.0)
    with pytest.raises(ProtocolscopeError, match="no feature 'colour'"):
        activation_separation(flat, "colour")
