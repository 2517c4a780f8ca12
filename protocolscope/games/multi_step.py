"""Multi-Step MNIST (section 6.3 of the paper).

Two agents each see a grayscale MNIST digit.  On every step both send
``message_bits`` bits and take ``u^a_t`` in 0..9; each receives the other's
previous-step message, so the last message is never received.  Only the last step
is rewarded: 0.5 for each agent whose ``u^a_T`` equals the other agent's digit.
With 1 bit per step, four steps of messages are needed to name a digit (T = 5).
"""

from __future__ import annotations

import torch
from torch import Tensor

from protocolscope.games.base import GameBatch, OptionSpec
from protocolscope.games.mnist_game import TwoAgentMnistGame


class MultiStep(TwoAgentMnistGame):
    name = "multi-step"
    description = "Multi-Step MNIST: name the other agent's digit after T-1 steps of bits."
    options = (
        OptionSpec("n_steps", 5, "steps per episode (>= 2); T-1 messages are received"),
        OptionSpec("message_bits", 1, "bits each agent sends per step (1..16)"),
        OptionSpec("mnist_dir", None, "directory of MNIST IDX files; default: embedded"),
        OptionSpec("pixel_scale", 1.0, "pixels in [0, pixel_scale]; 255: raw bytes (the "
                                       "original)"),
    )
    n_actions = 10
    obs_shape = (1, 28, 28)

    def __init__(self, n_steps: int = 5, message_bits: int = 1, mnist_dir: str | None = None,
                 pixel_scale: float = 1.0):
        super().__init__(n_steps, message_bits, mnist_dir, pixel_scale)

    def reset(self, batch_size: int, generator: torch.Generator, split: str = "train") -> GameBatch:
        return self._new_mnist_batch(batch_size, generator, split)

    def observe(self, batch: GameBatch, t: int) -> Tensor:
        return self._images(batch, self._split(batch))

    def action_mask(self, batch: GameBatch, t: int) -> Tensor:
        return torch.ones(batch.size, 2, 10, dtype=torch.bool)

    def step(
        self, batch: GameBatch, t: int, actions: Tensor, messages: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        self._record(batch, t, messages)
        last = t == self.n_steps - 1
        if last:
            correct = actions == batch.state["digits"].flip(1)
            reward = 0.5 * correct.float().sum(dim=1)
        else:
            reward = torch.zeros(batch.size)
        return self._fixed_length_end(batch, last, reward)

    def oracle_reward(self) -> float:
        return 1.0
