"""RIAL, reinforced inter-agent learning (section 5.1 of the paper).

The message is an action like any other: each agent's C-Net outputs Q-values for its
environment actions and for its ``2**message_bits`` words.  Both are chosen
epsilon-greedily; the word is sent as its binary digits and is the sender's own
previous-message input at the next step.  No gradient crosses the channel
(:meth:`Channel.deliver` detaches), so the message head learns from a TD loss of its
own, bootstrapped on the target network's ``max_m' Q_m^-``::

    L = L_u + sum_{t, b, a} alive * (y^m_t - Q_m(t, m^a_t))^2 / (B * n)

With ``rial_avg_q`` (the original code's ``model_avg_q``) both heads bootstrap on
``(max_u' Q_u^- + max_m' Q_m^-) / 2``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from torch import Tensor

from protocolscope.algorithms.base import Channel, Sent, epsilon_greedy
from protocolscope.algorithms.qlearning import QLearning, td_loss_per_member
from protocolscope.model.dru import DRU
from protocolscope.streams import Generators


@dataclass(frozen=True)
class QWordChannel(Channel):
    """A word chosen (epsilon-greedily) from ``2**message_bits`` message Q-values."""

    name: ClassVar[str] = "rial"
    own_message_input: ClassVar[bool] = True
    per_word: ClassVar[bool] = True

    def _sent(self, m: Tensor, index: Tensor, with_q: bool) -> Sent:
        word = self._word(index)
        q_taken = m.gather(-1, index.unsqueeze(-1)).squeeze(-1) if with_q else None
        return Sent(channel=word.channel, discrete=word.discrete, raw=word.raw,
                    message_input=index, q_taken=q_taken)

    def send(self, m: Tensor, *, dru: DRU, epsilon: float, noisy_channel: bool,
             generator: Generators) -> Sent:
        return self._sent(m, epsilon_greedy(m.detach(), None, epsilon, generator), True)

    def greedy(self, m: Tensor, threshold: float) -> Sent:
        return self._sent(m, m.argmax(dim=-1), False)


class RIAL(QLearning):
    """Q-learning of the actions and, separately, of the words."""

    name: ClassVar[str] = "rial"
    channel_class: ClassVar[type[Channel]] = QWordChannel
    message_q: ClassVar[bool] = True  # the target steps give max_m' Q_m^- too

    def loss(self, trace: Any, members: int) -> Tensor:
        # trace.qm_taken: Q_m of the word sent (QWordChannel.send); both heads' TD errors
        cfg = self.config
        return td_loss_per_member(trace, cfg.gamma, members, avg_q=cfg.rial_avg_q,
                                  reward_scale=cfg.reward_scale, rho=cfg.td_loss)
