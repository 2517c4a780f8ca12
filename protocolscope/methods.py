"""DIAL, RIAL and NoComm as objects: what each one's message head outputs, what it
sends on the channel, and what it feeds back as the next step's input.

One :class:`Method` per name (:func:`get_method`), used by the rollout (training,
evaluation, sampling), by decentralised agents and by the causal analysis, so that the
three play the same channel.  Every channel carries ``message_bits`` binary digits at
execution; the methods differ in how they get there (docs/learners.md, "Methods").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

from protocolscope.dru import DRU
from protocolscope.errors import require
from protocolscope.games.base import sample_legal
from protocolscope.streams import Generators, per_member


def epsilon_greedy(q: Tensor, mask: Tensor | None, epsilon: float,
                   generator: Generators) -> Tensor:
    """Greedy legal action with probability 1 - epsilon, else a uniform legal one."""
    if mask is not None:
        q = q.masked_fill(~mask, float("-inf"))
    greedy = q.argmax(dim=-1)
    if epsilon <= 0:
        return greedy
    if mask is None:
        mask = torch.ones_like(q, dtype=torch.bool)
    random = per_member(generator, mask, lambda g, x: sample_legal(x, g))
    explore = per_member(generator, greedy, lambda g, x: torch.rand(x.shape, generator=g))
    explore = explore < epsilon
    return torch.where(explore, random, greedy)


def index_to_bits(index: Tensor, bits: int) -> Tensor:
    """Message indices (...) -> their binary digits (..., bits) as floats, bit 0 first."""
    shifts = torch.arange(bits)
    return ((index.unsqueeze(-1) >> shifts) & 1).float()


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
        (B, n) the previous-message input of the next step (RIAL's message index).
    q_taken : Tensor or None
        (B, n) RIAL: the online Q-value of the message sent (its TD loss).
    """

    channel: Tensor
    discrete: Tensor
    raw: Tensor
    message_input: Tensor | None = None
    q_taken: Tensor | None = None


@dataclass(frozen=True)
class Method:
    """A learning method's channel, for messages of ``message_bits`` binary digits."""

    message_bits: int
    name: ClassVar[str]
    #: the C-Net has a MsgNet and reads its incoming messages
    listens: ClassVar[bool] = True
    #: the C-Net reads its own previous message (an index; row ``2**bits`` = "none yet")
    own_message_input: ClassVar[bool] = False
    #: the receivers get a real-valued function of the message output in training, and
    #: something else (its thresholded bits) at execution
    differentiable: ClassVar[bool] = False

    @property
    def message_outputs(self) -> int:
        """Width of the C-Net's message head."""
        raise NotImplementedError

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

    def message_target_max(self, m_target: Tensor) -> Tensor | None:
        """(B, n) what the message head's TD target bootstraps on; None without one."""
        return None


@dataclass(frozen=True)
class DIAL(Method):
    """``message_bits`` real values through the DRU (:class:`protocolscope.dru.DRU`).

    The gradient crosses the channel: in training the receivers get
    ``Logistic(m + noise)``, a differentiable function of the sender's ``m``, and
    ``Game.receive`` is linear in the sent messages, so autograd carries every
    receiver's TD error back into the sender, across agents and time.  That is the
    message head's only learning signal; it has no TD loss of its own.
    """

    name: ClassVar[str] = "dial"
    differentiable: ClassVar[bool] = True

    @property
    def message_outputs(self) -> int:
        return self.message_bits

    def send(self, m: Tensor, *, dru: DRU, epsilon: float, noisy_channel: bool,
             generator: Generators) -> Sent:
        raw = m.detach()
        return Sent(channel=dru(m, training=noisy_channel, generator=generator),
                    discrete=(raw > dru.threshold).float(), raw=raw)

    def greedy(self, m: Tensor, threshold: float) -> Sent:
        bits = (m > threshold).to(m.dtype)  # the DRU at execution
        return Sent(channel=bits, discrete=bits, raw=m)


@dataclass(frozen=True)
class RIAL(Method):
    """``2**message_bits`` message Q-values; the message index chosen from them is sent
    as its binary digits and is the next step's own-message input.  No gradient
    crosses the channel: the message head learns from its own TD loss."""

    name: ClassVar[str] = "rial"
    own_message_input: ClassVar[bool] = True

    @property
    def message_outputs(self) -> int:
        return 2**self.message_bits

    def _sent(self, m: Tensor, index: Tensor, with_q: bool) -> Sent:
        bits = index_to_bits(index, self.message_bits)
        q_taken = m.gather(-1, index.unsqueeze(-1)).squeeze(-1) if with_q else None
        return Sent(channel=bits, discrete=bits, raw=bits, message_input=index,
                    q_taken=q_taken)

    def send(self, m: Tensor, *, dru: DRU, epsilon: float, noisy_channel: bool,
             generator: Generators) -> Sent:
        return self._sent(m, epsilon_greedy(m.detach(), None, epsilon, generator), True)

    def greedy(self, m: Tensor, threshold: float) -> Sent:
        return self._sent(m, m.argmax(dim=-1), False)

    def message_target_max(self, m_target: Tensor) -> Tensor | None:
        return m_target.amax(-1)


@dataclass(frozen=True)
class NoComm(Method):
    """No message head and no MsgNet: the channel carries zeros, which nobody reads."""

    name: ClassVar[str] = "nocomm"
    listens: ClassVar[bool] = False

    @property
    def message_outputs(self) -> int:
        return 0

    def _zeros(self, m: Tensor) -> Sent:
        zeros = torch.zeros(*m.shape[:-1], self.message_bits)
        return Sent(channel=zeros, discrete=zeros, raw=zeros)

    def send(self, m: Tensor, *, dru: DRU, epsilon: float, noisy_channel: bool,
             generator: Generators) -> Sent:
        return self._zeros(m)

    def greedy(self, m: Tensor, threshold: float) -> Sent:
        return self._zeros(m)


#: name -> method class (the CLI's ``--method`` choices, in this order)
METHOD_CLASSES: dict[str, type[Method]] = {cls.name: cls for cls in (DIAL, RIAL, NoComm)}
METHODS = tuple(METHOD_CLASSES)


def get_method(name: str, message_bits: int) -> Method:
    """The :class:`Method` called ``name`` for messages of ``message_bits`` digits."""
    require(name in METHOD_CLASSES,
            f"unknown method {name!r}; choose one of {', '.join(METHODS)}")
    return METHOD_CLASSES[name](message_bits)
