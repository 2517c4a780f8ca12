"""The protocol metrics, each against a case whose answer is known exactly."""

import itertools
import math

import numpy as np
import pytest

from protocolscope.analysis import metrics as M
from protocolscope.episodes import Episodes
from protocolscope.errors import ProtocolscopeError


def _grid(values: int, attributes: int = 2, repeat: int = 5) -> np.ndarray:
    """(values**attributes * repeat, attributes): every meaning equally often."""
    rows = np.array(list(itertools.product(range(values), repeat=attributes)))
    return np.repeat(rows, repeat, axis=0)


def _record(meanings: np.ndarray, messages: np.ndarray, listener=None, vocab=None) -> Episodes:
    """A speaker -> listener record; the features are the meaning's attributes."""
    feats = {f"a{k}": meanings[:, k] for k in range(meanings.shape[1])}
    return Episodes.speaker_listener(messages, listener_actions=listener, features=feats,
                                     vocab_size=vocab)


# --- information ---------------------------------------------------------------------------


def test_mutual_information_exact_and_baseline():
    x = np.repeat(np.arange(4), 250)
    same = M.mutual_information(x, x, n_shuffles=10)
    assert same.value == pytest.approx(2.0) and same.upper_bound == pytest.approx(2.0)
    assert same.baseline_mean < 0.02 and same.z > 50
    m = _grid(4)  # two independent uniform attributes
    indep = M.mutual_information(m[:, 0], m[:, 1], n_shuffles=10)
    assert indep.value == pytest.approx(0.0, abs=1e-12)
    joint = M.mutual_information(m, m[:, 0])  # rows of a 2-D array are one symbol
    assert joint.value == pytest.approx(2.0)


def test_entropy_and_distinct_messages():
    colour = np.repeat(np.arange(3), 10)
    ep = _record(colour[:, None], colour + 1, vocab=4)
    h = M.message_entropy(ep)
    assert h.value == pytest.approx(math.log2(3)) and h.n_samples == 30
    assert h.upper_bound == pytest.approx(2.0) and math.isnan(h.baseline_mean)
    d = M.distinct_messages(ep)
    assert d.value == 3 and d.detail["counts"] == {"1": 10, "2": 10, "3": 10}


def test_speaker_consistency_known_answers():
    e = 400
    bit = np.repeat([0, 1], e // 2)
    messages = np.zeros((e, 1, 1), dtype=int)
    messages[:, 0, 0] = bit
    copy = M.speaker_consistency(Episodes.from_arrays(messages, actions=bit.reshape(e, 1, 1)))
    assert copy.value == pytest.approx(1.0) and copy.baseline_mean < 0.01
    other = np.tile([0, 1], e // 2)  # balanced against bit: independent
    free = M.speaker_consistency(Episodes.from_arrays(messages, actions=other.reshape(e, 1, 1)))
    assert free.value == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ProtocolscopeError, match="no actions"):
        M.speaker_consistency(Episodes.from_arrays(messages))


def test_signalling_and_listening_known_answers():
    colour = np.repeat(np.arange(3), 100)
    ep = _record(colour[:, None], colour + 1, listener=colour, vocab=4)
    sig = M.signalling_information(ep, "a0", n_shuffles=20)
    assert sig.value == pytest.approx(math.log2(3)) and sig.baseline_mean < 0.03
    assert sig.upper_bound == pytest.approx(math.log2(3))
    ic = M.instantaneous_coordination(ep)
    assert ic.value == pytest.approx(math.log2(3)) and ic.n_samples == 300
    deaf = _record(colour[:, None], colour + 1, listener=np.zeros(300, dtype=int))
    assert M.instantaneous_coordination(deaf).value == 0.0
    silent = _record(colour[:, None], np.zeros(300, dtype=int), listener=colour)
    assert M.signalling_information(silent, "a0").value == 0.0


def test_listener_that_combines_message_and_observation():
    """The listener acts on message xor its own bit: IC is 0, IC given its bit is 1 bit."""
    e = 400
    grid = _grid(2, repeat=e // 4)
    said, own = grid[:, 0], grid[:, 1]
    messages = np.zeros((e, 2, 2), dtype=int)
    messages[:, 0, 0] = said
    actions = np.zeros((e, 2, 2), dtype=int)
    actions[:, 1, 1] = said ^ own
    routing = np.full((e, 2, 2), -1)
    routing[:, 1, 1] = 0
    feats = {"bit": np.stack([said, own], axis=1)}
    ep = Episodes.from_arrays(messages, actions=actions, received_from=routing, features=feats)
    assert M.instantaneous_coordination(ep).value == pytest.approx(0.0, abs=1e-12)
    given = M.instantaneous_coordination(ep, given="bit", n_shuffles=10)
    assert given.value == pytest.approx(1.0) and given.baseline_mean < 0.01
    assert given.upper_bound == pytest.approx(1.0) and given.detail["given"] == ["bit"]
    z = np.repeat([0, 1], 200)
    cmi = M.conditional_mutual_information(z, z, z)  # nothing left once z is known
    assert cmi.value == pytest.approx(0.0, abs=1e-12)


def test_only_heard_messages_count():
    """Messages nobody hears (the listener's own step-0 message, the last step) are left out."""
    colour = np.repeat(np.arange(3), 10)
    ep = _record(colour[:, None], colour + 1)
    samples = M.message_samples(ep)
    assert samples.n == 30 and set(samples.agent) == {0} and set(samples.step) == {0}
    # without routing every alive message counts: the listener's zeros join in
    unrouted = Episodes.from_arrays(ep.messages, features=ep.features)
    assert M.message_samples(unrouted).n == 4 * 30


# --- compositionality ------------------------------------------------------------------------


def test_topsim_compositional_random_and_by_hand():
    m = _grid(4)
    assert M.topsim_score(m, m) == pytest.approx(1.0)
    rng = np.random.default_rng(0)
    lookup = rng.integers(0, 4, size=(16, 2))  # an arbitrary code word per meaning
    arbitrary = lookup[m[:, 0] * 4 + m[:, 1]]
    assert abs(M.topsim_score(m, arbitrary)) < 0.3
    # four meanings, message = (a0, a0 xor a1): worked out by hand in the docs, rho = -1/2
    meanings = np.array([[0, 0], [0, 1], [1, 0], [1, 1]])
    messages = np.array([[0, 0], [0, 1], [1, 1], [1, 0]])
    assert M.topsim_score(meanings, messages) == pytest.approx(-0.5)
    assert math.isnan(M.topsim_score(np.zeros((4, 1)), messages))  # constant meanings


def test_edit_distance():
    a = np.array([[1, 2, 3], [1, 2, 3], [1, M.PAD, M.PAD], [4, 5, 6]])
    b = np.array([[1, 2, 3], [2, 3, M.PAD], [1, 2, M.PAD], [6, 5, 4]])
    assert M.edit_distances(a, b).tolist() == [0, 1, 1, 2]
    m = _grid(3)
    assert M.topsim_score(m, m, message_metric="edit") == pytest.approx(1.0)


def test_posdis_disentangled_and_entangled():
    m = _grid(3)
    assert M.posdis_score(m, m) == pytest.approx(1.0)
    # a bijective but entangled code: each position mixes both attributes (mod 3)
    mixed = np.stack([(m[:, 0] + m[:, 1]) % 3, (m[:, 0] + 2 * m[:, 1]) % 3], axis=1)
    assert M.posdis_score(m, mixed) == pytest.approx(0.0, abs=1e-12)
    assert M.topsim_score(m, mixed) < 1
    with pytest.raises(ProtocolscopeError, match="two attributes"):
        M.posdis_score(m[:, :1], m)


def test_bosdis_order_free_and_shared_vocabulary():
    m = _grid(3)
    rng = np.random.default_rng(1)
    words = np.stack([m[:, 0], 3 + m[:, 1]], axis=1)  # each attribute its own symbols
    swap = rng.random(len(m)) < 0.5
    words[swap] = words[swap][:, ::-1]  # order carries nothing
    assert M.bosdis_score(m, words) == pytest.approx(1.0)
    assert M.posdis_score(m, words) < 0.5
    # binary attributes written with one shared vocabulary {0, 1}: the count of 0s is
    # 2 - a0 - a1, as informative about a0 as about a1, so every gap is 0
    b = _grid(2)
    assert M.bosdis_score(b, b) == pytest.approx(0.0, abs=1e-12)
    assert M.posdis_score(b, b) == pytest.approx(1.0)
    assert M.symbol_counts(np.array([[0, 1, 1, M.PAD]]), 3).tolist() == [[1, 2, 0]]


def test_context_independence_known_values():
    m = _grid(3)
    own = np.stack([m[:, 0], 3 + m[:, 1]], axis=1)
    assert M.context_independence_score(m, own) == pytest.approx(1.0)
    # binary attributes, shared symbols {0, 1}: the symbol 0 occurs in 3 of 4 meanings and
    # with the concept (a0 = 0) in 2 of them, so p(c | v) = 2/3, p(v | c) = 1
    b = _grid(2)
    assert M.context_independence_score(b, b) == pytest.approx(2 / 3)
    assert M.context_independence_score(b, b, positional=True) == pytest.approx(1.0)


def test_compositionality_on_episodes_with_baselines():
    m = _grid(4, repeat=10)
    ep = _record(m, np.stack([m[:, 0], 4 + m[:, 1]], axis=1), vocab=8)
    results = [M.topographic_similarity(ep, n_shuffles=10),
               M.positional_disentanglement(ep, n_shuffles=10),
               M.bag_of_symbols_disentanglement(ep, n_shuffles=10),
               M.context_independence(ep, n_shuffles=10)]
    for r in results:
        assert r.value == pytest.approx(1.0), r.name
        assert r.baseline_mean < 0.35 and r.excess > 0.6 and r.n_samples == 160, r.name
        assert r.detail["features"] == ["a0", "a1"] and r.detail["unit"] == "step"
    assert results[0].n_samples == 160  # under max_samples, every sample


def test_multi_step_code_is_one_word_per_episode():
    """A sender heard on two steps whose feature is fixed: auto unit is the episode."""
    e = 64
    a = np.repeat(_grid(2, repeat=1), e // 4, axis=0)
    messages = np.zeros((e, 3, 2, 1), dtype=int)
    messages[:, 0, 0, 0], messages[:, 1, 0, 0] = a[:, 0], a[:, 1]
    routing = np.full((e, 3, 2), -1)
    routing[:, 1:, 1] = 0
    feats = {"a": np.broadcast_to(a[:, None, None, :], (e, 3, 2, 2))}
    ep = Episodes.from_arrays(messages, received_from=routing, features=feats)
    assert M.resolve_unit(ep) == "episode"
    samples = M.message_samples(ep, unit="episode")
    assert samples.messages.shape == (e, 3) and (samples.messages[:, 2] == M.PAD).all()
    assert M.positional_disentanglement(ep, "a").value == pytest.approx(1.0)
    assert M.topographic_similarity(ep, "a").value == pytest.approx(1.0)
    assert M.message_samples(ep, unit="step").n == 2 * e


def test_protocol_metrics_applies_what_fits():
    m = _grid(4, repeat=4)
    ep = _record(m, np.stack([m[:, 0], 4 + m[:, 1]], axis=1), listener=m[:, 0] * 4 + m[:, 1])
    pm = M.protocol_metrics(ep, n_shuffles=5)
    assert pm.results["signalling_information[a0]"].value == pytest.approx(2.0)
    assert pm.results["instantaneous_coordination"].value == pytest.approx(4.0)
    assert {"topographic_similarity", "context_independence"} <= set(pm.results)
    one = _record(m[:, :1], m[:, 0])
    pm1 = M.protocol_metrics(one, n_shuffles=5)
    assert "nothing to compose" in pm1.skipped["compositionality"]
    assert pm1.skipped["speaker_consistency"] == "the record has no actions"
    d = pm.to_dict()
    assert d["results"]["message_entropy"]["value"] == pytest.approx(4.0)


def test_bad_arguments():
    colour = np.repeat(np.arange(3), 10)
    ep = _record(colour[:, None], colour + 1)
    with pytest.raises(ProtocolscopeError, match="unknown feature 'size'"):
        M.signalling_information(ep, "size")
    with pytest.raises(ProtocolscopeError, match="agent must be"):
        M.message_entropy(ep, agent=5)
    with pytest.raises(ProtocolscopeError, match="unit must be"):
        M.message_samples(ep, unit="word")
    with pytest.raises(ProtocolscopeError, match="no message that is heard from agent 1"):
        M.message_entropy(ep, agent=1)


def test_the_registry_runs_what_protocol_metrics_runs_and_takes_a_new_metric():
    """protocol_metrics reads METRICS: a chosen subset gives exactly those entries, and a
    metric registered from outside runs beside the built-in ones."""
    from protocolscope import make_game
    from protocolscope.analysis import (
        METRICS,
        Metric,
        MetricResult,
        metric_names,
        protocol_metrics,
        register_metric,
    )
    from protocolscope.execution.play import play, record_episodes
    from protocolscope.execution.policy import Policy
    from tests.test_play import CopyingParity

    policy = Policy(CopyingParity(), make_game("parity"), method="dial")
    ep = record_episodes(policy, play(policy, 100, seed=0, record=True), "parity", {})
    every = protocol_metrics(ep, n_shuffles=4)
    assert metric_names()[:6] == ["message_entropy", "distinct_messages",
                                  "speaker_consistency", "instantaneous_coordination",
                                  "signalling_information", "compositionality"]
    only = protocol_metrics(ep, n_shuffles=4, metrics=["signalling_information"])
    assert list(only.results) == ["signalling_information[bit]"]
    assert only.results["signalling_information[bit]"].value == \
        every.results["signalling_information[bit]"].value

    def words(ctx):
        n = int(ctx.episodes.messages.shape[0])
        return {"episodes_seen": MetricResult("episodes_seen", float(n), np.nan, np.nan, n,
                                              np.nan, "count", np.zeros(0))}

    register_metric(Metric("episodes_seen", (), "how many episodes", words))
    try:
        assert protocol_metrics(ep, n_shuffles=4).results["episodes_seen"].value == 100
        with pytest.raises(ProtocolscopeError, match="is registered"):
            register_metric(METRICS["episodes_seen"])
    finally:
        METRICS.pop("episodes_seen")
    with pytest.raises(ProtocolscopeError, match="metrics must be names of"):
        protocol_metrics(ep, metrics=["no_such_metric"])
