"""NoComm, the baseline without communication: Q-learning of the actions alone, with
a silent channel (no message head, no MsgNet; the channel carries zeros).

Its update is DIAL's (:meth:`protocolscope.algorithms.dial.DIAL.epoch_loss`) over this
channel: with nothing on the wire, only the environment head's TD loss is left.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

from protocolscope.algorithms.base import Channel, Sent
from protocolscope.algorithms.dial import DIAL
from protocolscope.model.dru import DRU
from protocolscope.streams import Generators


@dataclass(frozen=True)
class SilentChannel(Channel):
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


class NoComm(DIAL):
    """Q-learning of the actions; nothing is sent."""

    name: ClassVar[str] = "nocomm"
    channel_class: ClassVar[type[Channel]] = SilentChannel
