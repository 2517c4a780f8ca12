"""Protocols across seeds: relabelling, agent matching, clustering, and the shipped -NS runs."""

from pathlib import Path

import numpy as np
import pytest

from protocolscope.analysis.compare import (
    SenderCode,
    cluster_protocols,
    code_agreement,
    compare_protocols,
)
from protocolscope.episodes import Episodes
from protocolscope.errors import ProtocolscopeError
from protocolscope.reports.runs import compare_runs

ROOT = Path(__file__).resolve().parent.parent
TRAINED = ROOT / "trained"


def _code(table: list[list[int]]) -> SenderCode:
    counts = np.array(table)
    return SenderCode(contexts=tuple((i,) for i in range(len(counts))),
                      words=tuple(str(w) for w in range(counts.shape[1])), counts=counts,
                      agent=0, features=())


def test_code_agreement_known_values():
    parity = _code([[10, 0], [0, 10], [10, 0], [0, 10]])  # context x -> x % 2
    half = _code([[10, 0], [10, 0], [0, 10], [0, 10]])  # context x -> x // 2
    flipped = _code([[0, 10], [10, 0], [0, 10], [10, 0]])
    same = code_agreement(parity, flipped)
    assert same.agreement == pytest.approx(1.0) and same.kappa == pytest.approx(1.0)
    assert same.relabelling == {"0": "1", "1": "0"} and same.chance == pytest.approx(0.5)
    other = code_agreement(parity, half)
    assert other.agreement == pytest.approx(0.5) and other.kappa == pytest.approx(0.0)
    noisy = _code([[9, 1], [1, 9], [9, 1], [1, 9]])  # 10 % of each context flipped
    n = code_agreement(parity, noisy)
    assert n.agreement == pytest.approx(0.9) and n.kappa == pytest.approx(0.8)
    silent = _code([[10, 0]] * 4)
    assert code_agreement(silent, silent).kappa == 1.0  # both say nothing, the same way
    assert code_agreement(parity, silent).kappa == pytest.approx(0.0)
    partial = SenderCode(contexts=((0,), (9,)), words=("0", "1"),
                         counts=np.array([[10, 0], [0, 30]]), agent=0, features=())
    p = code_agreement(parity, partial)
    assert p.n_contexts == 1 and p.coverage == pytest.approx((10 / 40 + 10 / 40) / 2)


def _colour_digit_record(senders=("parity", "colour"), flip=(0, 0), e=400, seed=0) -> Episodes:
    """Two agents with a digit and a colour each; agent a sends senders[a] (xor flip[a])."""
    rng = np.random.default_rng(seed)
    digit, colour = rng.integers(0, 10, (e, 2)), rng.integers(0, 2, (e, 2))
    messages = np.zeros((e, 2, 2, 1), dtype=int)
    for a, what in enumerate(senders):
        said = digit[:, a] % 2 if what == "parity" else colour[:, a]
        messages[:, 0, a, 0] = said ^ flip[a]
    routing = np.full((e, 2, 2), -1)
    routing[:, 1, 0], routing[:, 1, 1] = 1, 0
    return Episodes.from_arrays(messages, received_from=routing,
                                features={"digit": digit, "colour": colour})


def test_same_protocol_up_to_relabelling_and_agent_swap():
    a = _colour_digit_record(("parity", "colour"))
    b = _colour_digit_record(("colour", "parity"), flip=(1, 0), seed=1)
    c = compare_protocols(a, b)
    assert c.same and c.kappa == pytest.approx(1.0)
    assert c.agent_map == {0: 1, 1: 0}
    assert c.pairs[0].relabelling == {"0": "0", "1": "1"}
    assert c.pairs[1].relabelling == {"0": "1", "1": "0"}  # b's agent 0 says 1 - colour
    assert c.features == ("colour", "digit")
    # matching agent i to agent i only, the swap is a different protocol
    assert not compare_protocols(a, b, agents="same").same
    shared = _colour_digit_record(("parity", "parity"), seed=2)
    d = compare_protocols(a, shared)
    assert not d.same and abs(d.kappa) < 0.2 and d.pairs[0].kappa > 0.99
    assert d.to_dict()["same"] is False


def test_cluster_hand_built_records():
    records = {"ns0": _colour_digit_record(("parity", "colour")),
               "shared0": _colour_digit_record(("parity", "parity"), seed=3),
               "ns1": _colour_digit_record(("colour", "parity"), flip=(1, 1), seed=4),
               "shared1": _colour_digit_record(("parity", "parity"), flip=(1, 0), seed=5)}
    cl = cluster_protocols(records)
    assert cl.labels.tolist() == [0, 1, 0, 1] and cl.n_protocols == 2
    assert cl.groups() == [["ns0", "ns1"], ["shared0", "shared1"]]
    assert "protocol 1: ns0, ns1" in cl.to_text()
    assert cl.plot().axes  # draws


def test_bad_arguments():
    a = _colour_digit_record()
    with pytest.raises(ProtocolscopeError, match="agents must be"):
        compare_protocols(a, a, agents="best")
    with pytest.raises(ProtocolscopeError, match="unknown feature"):
        compare_protocols(a, a, features=("size",))


NS = ("colourdigit_dialns", "colourdigit_dialnscopy", "colourdigit_rialns",
      "colourdigit_rialnscopy")
SHARED = ("colourdigit_dial", "colourdigit_rial")


@pytest.mark.skipif(not all((TRAINED / n / "checkpoint.pt").exists() for n in NS + SHARED),
                    reason="the Colour-Digit checkpoints are not in trained/")
def test_shipped_colour_digit_runs_form_two_protocols():
    """-NS: one agent sends its parity, the other its colour; shared: both the parity."""
    names = SHARED + NS
    cl = compare_runs([TRAINED / n for n in names], n_episodes=500)
    assert cl.names == names
    assert cl.groups() == [list(SHARED), list(NS)]
    k = cl.kappa
    assert k[:2, 2:].max() < 0.2 and k[2:, 2:].min() > 0.7 and k[0, 1] > 0.7
    # rialns has its parity sender in agent 2's seat: matched across the swap
    swap = cl.comparisons[names.index("colourdigit_dialns"), names.index("colourdigit_rialns")]
    assert swap.agent_map == {0: 1, 1: 0} and swap.same


def _parity_record(listens: bool, seed: int = 0, n: int = 300):
    from protocolscope import make_game
    from protocolscope.execution.play import play, record_episodes
    from protocolscope.execution.policy import Policy
    from tests.test_play import CopyingParity

    policy = Policy(CopyingParity(listens), make_game("parity"), method="dial")
    return record_episodes(policy, play(policy, n, seed=seed, record=True), "parity",
                           {"seed": seed})


def _naive_kappa(x, y):
    """Cohen's kappa written out, over the labels seen."""
    n = len(x)
    agree = sum(int(p == q) for p, q in zip(x, y, strict=True)) / n
    labels = set(x) | set(y)
    chance = sum((list(x).count(v) / n) * (list(y).count(v) / n) for v in labels)
    return (agree - chance) / (1 - chance), agree


def test_behaviour_of_the_same_listener_agrees_and_of_a_deaf_one_is_the_oracles():
    from protocolscope.analysis import compare_behaviour

    listening, again, deaf = _parity_record(True), _parity_record(True), _parity_record(False)
    same = compare_behaviour(listening, again, n_shuffles=10)
    assert same.kappa == 1.0 and same.agreement == 1.0 and same.same
    assert same.agent_map == {1: 1} and same.n_decisions == 300  # agent 1 hears, once
    assert abs(same.baseline_mean) < 0.2  # shuffled episodes: its actions are unrelated
    # a listener that ignores what it hears: the oracle counts the same decisions by hand
    other = compare_behaviour(listening, deaf, n_shuffles=10)
    ok = listening.received_from[:, :, 1] >= 0
    x, y = listening.actions[:, :, 1][ok].tolist(), deaf.actions[:, :, 1][ok].tolist()
    kappa, agree = _naive_kappa(x, y)
    assert other.kappa == pytest.approx(kappa, abs=1e-12)
    assert other.agreement == pytest.approx(agree, abs=1e-12)
    assert not other.same and abs(other.kappa) < 0.2


def test_behaviour_needs_the_same_episodes():
    from protocolscope.analysis import compare_behaviour

    with pytest.raises(ProtocolscopeError, match="not the same episodes"):
        compare_behaviour(_parity_record(True, seed=0), _parity_record(True, seed=1))
