"""What every learning algorithm is made of: a channel and a learning rule.

A :class:`Channel` says what the senders of one step put on the wire: the width of the
C-Net's message head, what is sent in training (:meth:`Channel.send`) and at execution
(:meth:`Channel.greedy`), and the previous-message input.  Every channel carries
``message_bits`` binary digits at execution; the algorithms differ in how they get there.

An :class:`Algorithm` is the learning rule around a channel: its
:meth:`Algorithm.epoch_loss` plays one batch with the rollout engine
(:mod:`protocolscope.algorithms.rollout`) and scores it, top to bottom in the algorithm's
own file; what it keeps beside the online network (a target network) and does between
epochs.  docs/learners.md, "Algorithms", documents the interface and each algorithm.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor

from protocolscope.algorithms.rollout import Act, Trace, greedy_action
from protocolscope.games.base import sample_legal
from protocolscope.model.dru import DRU
from protocolscope.streams import Generators, per_member, rand

#: a :class:`protocolscope.config.TrainConfig` (not imported: config imports this package)
TrainConfig = Any
#: a :class:`protocolscope.training.learner.Learner` (not imported: training is above)
Learner = Any


def epsilon_greedy(q: Tensor, mask: Tensor | None, epsilon: float,
                   generator: Generators) -> Tensor:
    """Greedy legal action with probability 1 - epsilon, else a uniform legal one."""
    greedy = greedy_action(q, mask)
    if epsilon <= 0:
        return greedy
    if mask is None:
        mask = torch.ones_like(q, dtype=torch.bool)
    random = per_member(generator, mask, lambda g, x: sample_legal(x, g))
    explore = per_member(generator, greedy, lambda g, x: rand(x.shape, g))
    explore = explore < epsilon
    return torch.where(explore, random, greedy)


def explore(epsilon: float, generator: Generators) -> Act:
    """The rollout's ``act`` of epsilon-greedy Q-learning (:func:`epsilon_greedy`)."""
    return lambda q, mask: epsilon_greedy(q, mask, epsilon, generator)


def index_to_bits(index: Tensor, bits: int) -> Tensor:
    """Message indices (...) -> their binary digits (..., bits) as floats, bit 0 first."""
    shifts = torch.arange(bits, device=index.device)
    return ((index.unsqueeze(-1) >> shifts) & 1).float()


def word_codebook(bits: int) -> Tensor:
    """(2**bits, bits) the binary digits of every word, bit 0 first."""
    return index_to_bits(torch.arange(2**bits), bits)


def per_member_sum(x: Tensor, members: int) -> Tensor:
    """(S,) sums of a (T, S*B, ...) tensor over each member's rows (member-major)."""
    t, rows = x.shape[:2]
    return x.reshape(t, members, rows // members, -1).sum(dim=(0, 2, 3))


@dataclass(frozen=True)
class Sent:
    """What the senders of one step put on the channel, all (B, n, ...) tensors.

    Attributes
    ----------
    channel : Tensor
        (B, n, bits) what the receivers get.
    discrete : Tensor
        (B, n, bits) the 0/1 bits the game sees and the episode records.
    raw : Tensor
        (B, n, bits) the pre-channel value recorded as ``messages_raw``.
    message_input : Tensor or None
        (B, n) the word sent: the next step's previous-message input (RIAL) and what
        a word channel's loss scores (policy gradient).
    q_taken : Tensor or None
        (B, n) RIAL: the online Q-value of the message sent (its TD loss).
    """

    channel: Tensor
    discrete: Tensor
    raw: Tensor
    message_input: Tensor | None = None
    q_taken: Tensor | None = None


@dataclass(frozen=True)
class Channel:
    """An algorithm's channel, for messages of ``message_bits`` binary digits."""

    message_bits: int
    name: ClassVar[str]
    #: the C-Net has a MsgNet and reads its incoming messages
    listens: ClassVar[bool] = True
    #: the C-Net reads its own previous message (an index; row ``2**bits`` = "none yet")
    own_message_input: ClassVar[bool] = False
    #: the receivers get a real value in training (DIAL's logistic of the noisy message)
    #: and its thresholded bits at execution, so batch norm statistics of training may not
    #: fit execution (recalibration); a word channel sends the same kind of word in both
    changes_at_execution: ClassVar[bool] = False
    #: the message head scores 2**bits words (one output per word, not per bit)
    per_word: ClassVar[bool] = False
    #: the receivers' errors reach the sender through :meth:`deliver` (DIAL, Gumbel)
    gradient_crosses: ClassVar[bool] = False
    #: options the channel reads from the config (``temperature``: gumbel)
    temperature: float = 1.0

    @property
    def message_outputs(self) -> int:
        """Width of the C-Net's message head."""
        return 2**self.message_bits if self.per_word else self.message_bits

    def initial_message_input(self, rows: int, n_agents: int) -> Tensor | None:
        """(rows, n) previous-message input of the first step; None if there is none."""
        if not self.own_message_input:
            return None
        return torch.full((rows, n_agents), 2**self.message_bits, dtype=torch.long)

    def send(self, m: Tensor, *, dru: DRU, epsilon: float, noisy_channel: bool,
             generator: Generators) -> Sent:
        """The messages of one step of a rollout, from the message head's output ``m``."""
        raise NotImplementedError

    def greedy(self, m: Tensor, threshold: float) -> Sent:
        """Execution: the discrete messages of ``m`` with no exploration and no noise
        (what :meth:`send` gives with ``epsilon=0`` and the noiseless channel)."""
        raise NotImplementedError

    def deliver(self, sent: Tensor) -> Tensor:
        """What the receivers get of ``sent``: without a gradient, unless the channel
        says otherwise (:attr:`gradient_crosses`)."""
        return sent.detach()

    def _word(self, index: Tensor) -> Sent:
        """A word channel's step: ``index`` sent as its binary digits."""
        bits = index_to_bits(index, self.message_bits)
        return Sent(channel=bits, discrete=bits, raw=bits, message_input=index)


class Algorithm:
    """A learning rule over a channel (module docstring).

    The learner (:class:`protocolscope.training.learner.Learner`) calls, per epoch:
    :meth:`before_epoch`, then :meth:`epoch_loss` (one batch played and scored), then
    backpropagates the loss and takes one optimiser step.  :meth:`extra_state` and
    :meth:`load_extra_state` say what a checkpoint holds besides the online network and
    the optimiser.
    """

    name: ClassVar[str]
    channel_class: ClassVar[type[Channel]]
    #: network outputs after the action scores and the message head (a value baseline)
    extra_outputs: ClassVar[int] = 0
    #: the checkpoint holds a target network
    has_target: ClassVar[bool] = False

    def __init__(self, config: TrainConfig) -> None:
        self.config = config

    @classmethod
    def extra_outputs_of(cls, config: TrainConfig) -> int:
        """The network outputs after the message head that ``config`` needs."""
        return cls.extra_outputs

    @classmethod
    def channel(cls, message_bits: int, config: TrainConfig | None = None) -> Channel:
        """This algorithm's channel for ``message_bits`` digits."""
        return cls.channel_class(message_bits)

    # --------------------------------------------------------------- one epoch
    def setup(self, net: torch.nn.Module) -> None:
        """Build what the algorithm keeps beside the online network ``net``."""

    def before_epoch(self, net: torch.nn.Module, epoch: int) -> None:
        """Before epoch ``epoch`` (0-based) is played."""

    def sync_target(self, net: torch.nn.Module) -> None:
        """Reset a target network to ``net`` now (nothing, without one)."""

    def epoch_loss(self, learner: Learner, generators: Generators,
                   batch: Any = None) -> tuple[Tensor, Trace]:
        """(S,) each member's loss of one batch played with exploration and the training
        channel, and its trace; ``batch``: episodes already started (a compiled epoch)."""
        raise NotImplementedError

    # ------------------------------------------------------------- checkpoints
    def extra_state(self, k: int) -> dict[str, Any]:
        """Member ``k``'s extra networks, for its checkpoint (``{"target": CNet}``)."""
        return {}

    def load_extra_state(self, states: list[dict[str, Any]]) -> None:
        """Restore the extra networks from the members' raw checkpoints."""
