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

import torch
from torch import Tensor

from protocolscope.algorithms.base import Channel, Learner, Sent, epsilon_greedy, explore
from protocolscope.algorithms.qlearning import QLearning, td_loss_per_member
from protocolscope.algorithms.rollout import Step, StepObserver, Trace, rollout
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


class MessageQ(StepObserver):
    """The online Q-value of the word each agent sent (``qm_taken``: its TD loss)."""

    def __init__(self) -> None:
        self.q_taken: list[Tensor] = []

    def after_step(self, step: Step) -> None:
        self.q_taken.append(step.sent.q_taken)

    def finish(self) -> dict[str, Tensor]:
        return {"qm_taken": torch.stack(self.q_taken)}


class RIAL(QLearning):
    """Q-learning of the actions and, separately, of the words."""

    name: ClassVar[str] = "rial"
    channel_class: ClassVar[type[Channel]] = QWordChannel

    def epoch_loss(self, learner: Learner, generators: Generators,
                   batch: Any = None) -> tuple[Tensor, Trace]:
        cfg = self.config
        channel = self.channel(learner.game.message_bits, cfg)
        # 1. The rollout: actions and words epsilon-greedy (the word by QWordChannel.send),
        #    nothing crosses the channel (Channel.deliver detaches).  The target network
        #    steps beside the online one and also gives max_m' Q_m^-; MessageQ keeps the
        #    online Q-value of each word sent.
        target = self.target_step(channel, message_q=True)
        trace = rollout(learner.net, learner.game, cfg.batch_size, generators,
                        channel=channel, dru=learner.dru,
                        act=explore(learner.epsilon, generators), epsilon=learner.epsilon,
                        noisy_channel=True, observers=[target, MessageQ()], batch=batch)
        # 2. The TD targets of both heads with the target network (with rial_avg_q, the
        #    mean of the two maxima), and 3. the loss: the environment head's TD loss plus
        #    the message head's.  The learner backpropagates it, each head into its own
        #    agent only.
        losses = td_loss_per_member(trace, cfg.gamma, learner.size, avg_q=cfg.rial_avg_q,
                                    reward_scale=cfg.reward_scale, rho=cfg.td_loss)
        return losses, trace
