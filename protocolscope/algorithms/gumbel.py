"""DIAL with a straight-through Gumbel-softmax channel (Jang, Gu, Poole 2017; Maddison
et al. 2017; Havrylov and Titov 2017 for emergent communication).

The message head scores the ``2**message_bits`` words, ``l`` (logits).  In training
the channel draws Gumbel noise ``g = -log(-log u)``, ``u ~ U(0, 1)``, and forms the
relaxed sample ``y = softmax((l + g) / tau)``; it sends the one-hot word
``onehot(argmax y)`` as its binary digits, and the gradient is the relaxed sample's
(straight-through)::

    y_st = onehot(argmax y) + y - stopgrad(y)      (forward: the one-hot word exactly)
    sent = y_st @ C                                (C: each word's binary digits)

At execution the channel sends the word ``argmax l``.  So training and test send the
same kind of message, a discrete word, unlike the DRU, which trains on a noisy
logistic and tests on a hard bit.  Everything else is DIAL's: Q-learning of the
actions with a target network, and the message head learning only from the
receivers' TD errors, which cross the channel.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

from protocolscope.algorithms.base import Channel, Sent, TrainConfig, word_codebook
from protocolscope.algorithms.dial import DIAL
from protocolscope.model.dru import DRU
from protocolscope.streams import Generators, per_member, rand

#: u is drawn in [TINY, 1): log(-log(u)) stays finite
TINY = 1e-10


def gumbel_noise(like: Tensor, generator: Generators) -> Tensor:
    """Standard Gumbel noise of ``like``'s shape, from each member's generator."""
    u = per_member(generator, like, lambda g, x: rand(x.shape, g))
    return -torch.log(-torch.log(u.clamp_(min=TINY)))


def straight_through(logits: Tensor, noise: Tensor, temperature: float) -> Tensor:
    """The one-hot word of ``argmax(logits + noise)`` in the forward pass, with the
    gradient of ``softmax((logits + noise) / temperature)``."""
    soft = torch.softmax((logits + noise) / temperature, dim=-1)
    hard = torch.nn.functional.one_hot(soft.argmax(-1), logits.shape[-1]).to(soft.dtype)
    return hard + (soft - soft.detach())  # exactly the one-hot word in the forward pass


@dataclass(frozen=True)
class GumbelChannel(Channel):
    """A word of ``2**message_bits``: a straight-through Gumbel-softmax sample in
    training, the most likely word at execution; sent as binary digits."""

    name: ClassVar[str] = "gumbel"
    per_word: ClassVar[bool] = True
    gradient_crosses: ClassVar[bool] = True

    def send(self, m: Tensor, *, dru: DRU, epsilon: float, noisy_channel: bool,
             generator: Generators) -> Sent:
        if not noisy_channel:
            return self.greedy(m, dru.threshold)
        y = straight_through(m, gumbel_noise(m, generator), self.temperature)
        bits = y @ word_codebook(self.message_bits).to(y)  # forward: the word's digits
        discrete = bits.detach()
        return Sent(channel=bits, discrete=discrete, raw=discrete,
                    message_input=y.detach().argmax(-1))

    def greedy(self, m: Tensor, threshold: float) -> Sent:
        return self._word(m.argmax(dim=-1))

    def deliver(self, sent: Tensor) -> Tensor:
        # No detach: the straight-through gradient carries the receivers' TD errors
        # back into the sender's word logits, as DIAL's DRU does.
        return sent


class Gumbel(DIAL):
    """DIAL's learner with the Gumbel-softmax channel: the update is
    :meth:`protocolscope.algorithms.dial.DIAL.epoch_loss` over :class:`GumbelChannel`."""

    name: ClassVar[str] = "gumbel"
    channel_class: ClassVar[type[Channel]] = GumbelChannel

    @classmethod
    def channel(cls, message_bits: int, config: TrainConfig | None = None) -> Channel:
        temperature = 1.0 if config is None else config.gumbel_temperature
        return GumbelChannel(message_bits, temperature=temperature)
