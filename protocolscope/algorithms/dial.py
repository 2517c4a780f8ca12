"""DIAL, differentiable inter-agent learning (section 5.2 of the paper).

Each agent's C-Net outputs Q-values for its environment actions and ``message_bits``
real-valued messages ``m``.  In training the messages go through the DRU,
``Logistic(m + N(0, sigma^2))`` (:class:`protocolscope.model.dru.DRU`), and the receivers
get that real value; at execution the DRU thresholds, ``1{m > threshold}``.

The environment head learns by Q-learning with a target network
(:mod:`protocolscope.algorithms.qlearning`).  The message head has no loss of its
own: its only learning signal is the receivers' TD errors, backpropagated through the
channel into the sender, across agents and time.  That happens because
:meth:`DRUChannel.deliver` hands the receivers the DRU's output with its autograd
graph, and ``Game.receive`` is linear in what is sent, so ``dL/dm`` exists.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from torch import Tensor

from protocolscope.algorithms.base import Channel, Sent
from protocolscope.algorithms.qlearning import QLearning
from protocolscope.model.dru import DRU
from protocolscope.streams import Generators


@dataclass(frozen=True)
class DRUChannel(Channel):
    """``message_bits`` real values through the DRU."""

    name: ClassVar[str] = "dial"
    differentiable: ClassVar[bool] = True
    gradient_crosses: ClassVar[bool] = True

    def send(self, m: Tensor, *, dru: DRU, epsilon: float, noisy_channel: bool,
             generator: Generators) -> Sent:
        raw = m.detach()
        return Sent(channel=dru(m, training=noisy_channel, generator=generator),
                    discrete=(raw > dru.threshold).float(), raw=raw)

    def greedy(self, m: Tensor, threshold: float) -> Sent:
        bits = (m > threshold).to(m.dtype)  # the DRU at execution
        return Sent(channel=bits, discrete=bits, raw=m)

    def deliver(self, sent: Tensor) -> Tensor:
        # No detach: the receivers' TD errors flow back through the DRU into the
        # sender's message head.  This is DIAL's gradient across the channel.
        return sent


class DIAL(QLearning):
    """Q-learning of the actions; the messages learn through the channel."""

    name: ClassVar[str] = "dial"
    channel_class: ClassVar[type[Channel]] = DRUChannel
    # loss: QLearning's TD loss of the environment head alone; the gradient reaching the
    # message head is the one that crosses the channel (DRUChannel.deliver)
