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

One update, top to bottom, is :meth:`DIAL.epoch_loss` below and the learner's step
(:meth:`protocolscope.training.learner.Learner.train_epoch`): backpropagate the loss,
clip each run's gradient, one optimiser step.  The same update in one file, as the paper
writes it, is :mod:`protocolscope.algorithms.dial_textbook`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from torch import Tensor

from protocolscope.algorithms.base import Channel, Learner, Sent, explore
from protocolscope.algorithms.qlearning import QLearning, td_loss_per_member
from protocolscope.algorithms.rollout import Trace, rollout
from protocolscope.model.dru import DRU
from protocolscope.streams import Generators


@dataclass(frozen=True)
class DRUChannel(Channel):
    """``message_bits`` real values through the DRU."""

    name: ClassVar[str] = "dial"
    changes_at_execution: ClassVar[bool] = True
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

    def epoch_loss(self, learner: Learner, generators: Generators,
                   batch: Any = None) -> tuple[Tensor, Trace]:
        cfg = self.config
        channel = self.channel(learner.game.message_bits, cfg)
        # 1. The rollout: B episodes per run, all agents in one network call per step,
        #    actions epsilon-greedy, messages through the noisy DRU.  The message crosses
        #    with its graph (DRUChannel.deliver), so the receivers' Q-values at t + 1 are
        #    functions of the senders' message heads at t.  The target network theta^-
        #    steps beside the online one, without gradients.
        target = self.target_step(channel)
        trace = rollout(learner.net, learner.game, cfg.batch_size, generators,
                        channel=channel, dru=learner.dru,
                        act=explore(learner.epsilon, generators), epsilon=learner.epsilon,
                        noisy_channel=True, observers=[target], batch=batch)
        # 2. The TD target with the target network, y_t = r_t + gamma max_u' Q^-(t+1, u'),
        #    and 3. the loss sum alive * (y_t - Q(t, u_t))^2 / (B n) of the environment
        #    head alone: the message head has none.  The learner backpropagates it through
        #    the channel into the senders, across agents and time.
        losses = td_loss_per_member(trace, cfg.gamma, learner.size,
                                    reward_scale=cfg.reward_scale, rho=cfg.td_loss)
        return losses, trace
