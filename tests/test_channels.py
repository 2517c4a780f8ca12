"""The DIAL, RIAL and NoComm channels against naive per-element oracles."""

from __future__ import annotations

import pytest
import torch

from protocolscope import ProtocolscopeError, TrainConfig
from protocolscope.algorithms import METHODS, DRUChannel, QWordChannel, SilentChannel, get_channel
from protocolscope.model.dru import DRU
from protocolscope.model.network import build_network

B, N, BITS = 5, 3, 2


def _bits_of(index: int, bits: int) -> list[float]:
    return [float((index // 2**i) % 2) for i in range(bits)]


def _head(method, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, N, method.message_outputs, generator=g)


def test_names_widths_and_inputs():
    assert METHODS == ("dial", "rial", "nocomm", "pg", "gumbel", "ppo", "ppo-words",
                       "ppo-nocomm")
    dial, rial, nocomm = (get_channel(m, BITS) for m in METHODS[:3])
    assert (type(dial), type(rial), type(nocomm)) == (DRUChannel, QWordChannel, SilentChannel)
    assert [m.message_outputs for m in (dial, rial, nocomm)] == [BITS, 2**BITS, 0]
    assert [m.listens for m in (dial, rial, nocomm)] == [True, True, False]
    assert [m.own_message_input for m in (dial, rial, nocomm)] == [False, True, False]
    assert [m.changes_at_execution for m in (dial, rial, nocomm)] == [True, False, False]
    assert dial.initial_message_input(B, N) is None
    assert nocomm.initial_message_input(B, N) is None
    first = rial.initial_message_input(B, N)
    assert first.dtype == torch.long and first.shape == (B, N)
    assert (first == 2**BITS).all()  # the "no message yet" row


def test_unknown_method_is_one_error():
    with pytest.raises(ProtocolscopeError, match="unknown method 'dail'"):
        get_channel("dail", BITS)


@pytest.mark.parametrize("method", METHODS)
def test_the_network_is_built_for_the_method(method):
    cfg = TrainConfig(game="switch", method=method, hidden=8, batch_size=4, epochs=1)
    game = cfg.make_game()
    spec = build_network(cfg, game).spec
    channel = get_channel(method, game.message_bits)
    assert (spec.message_outputs, spec.listens, spec.own_message_input) == (
        channel.message_outputs, channel.listens, channel.own_message_input)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("threshold", [0.0, 0.3])
def test_greedy_is_send_without_exploration_or_noise(method, threshold):
    channel = get_channel(method, BITS)
    m = _head(channel)
    sent = channel.send(m, dru=DRU(2.0, threshold), epsilon=0.0, noisy_channel=False,
                        generator=torch.Generator().manual_seed(1))
    greedy = channel.greedy(m, threshold)
    for name in ("channel", "discrete"):
        assert torch.equal(getattr(sent, name), getattr(greedy, name)), name
    if greedy.message_input is None:
        assert sent.message_input is None
    else:
        assert torch.equal(sent.message_input, greedy.message_input)


def test_dial_sends_the_dru_and_the_gradient_crosses():
    channel, dru = get_channel("dial", BITS), DRU(sigma=2.0, threshold=0.25)
    m = _head(channel).requires_grad_(True)
    sent = channel.send(m, dru=dru, epsilon=0.5, noisy_channel=True,
                        generator=torch.Generator().manual_seed(7))
    noise = torch.randn(m.shape, generator=torch.Generator().manual_seed(7))
    assert torch.equal(sent.channel, torch.sigmoid(m + 2.0 * noise))
    sent.channel.sum().backward()
    assert m.grad is not None and (m.grad != 0).all()
    for b in range(B):
        for a in range(N):
            for k in range(BITS):
                value = float(m.detach()[b, a, k])
                assert float(sent.discrete[b, a, k]) == float(value > 0.25)
                assert float(sent.raw[b, a, k]) == value
    assert sent.message_input is None and sent.q_taken is None


def test_rial_sends_the_bits_of_an_epsilon_greedy_index():
    channel = get_channel("rial", BITS)
    m = _head(channel)
    greedy = channel.send(m, dru=DRU(), epsilon=0.0, noisy_channel=True,
                          generator=torch.Generator().manual_seed(3))
    explored = channel.send(m, dru=DRU(), epsilon=1.0, noisy_channel=True,
                            generator=torch.Generator().manual_seed(3))
    for b in range(B):
        for a in range(N):
            best = max(range(2**BITS), key=lambda i, b=b, a=a: float(m[b, a, i]))
            assert int(greedy.message_input[b, a]) == best
            for sent in (greedy, explored):
                index = int(sent.message_input[b, a])
                assert sent.channel[b, a].tolist() == _bits_of(index, BITS)
                assert torch.equal(sent.discrete, sent.channel)
                assert float(sent.q_taken[b, a]) == float(m[b, a, index])
    assert not torch.equal(greedy.message_input, explored.message_input)  # it explored


def test_nocomm_sends_zeros():
    channel = get_channel("nocomm", BITS)
    m = torch.zeros(B, N, 0)
    for sent in (channel.send(m, dru=DRU(), epsilon=1.0, noisy_channel=True,
                              generator=torch.Generator()), channel.greedy(m, 0.0)):
        assert sent.channel.shape == (B, N, BITS) and not sent.channel.any()
        assert sent.message_input is None and sent.q_taken is None
