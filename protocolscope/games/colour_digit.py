"""Colour-Digit MNIST (section 6.3 of the paper).

Two agents each see a random digit ``d^a`` in a random colour ``c^a`` (a 2x28x28
image with the digit in channel ``c^a``).  On every step but the last both send
``message_bits`` bits; on the last step each receives the other's previous message
and chooses ``u^a`` in {0, 1} (earlier steps allow only action 0; with
``first_actions="all"`` both, unrewarded, as the original code, whose
game/ColorDigit.lua ``getActionRange`` returns nil: every action on every step).  The reward,
given at the last step, is ``r(1) + r(2)`` with

    r(a) = 2 (-1)^(u^a + c^a + d^a') + (-1)^(u^a + d^a + c^a')

where ``d`` enters through its parity.  The oracle gets 4 on average: it makes the
weight-2 term +1 always and the weight-1 term is then +1 or -1 with equal chance
(3 + 1) / 2 = 2 per agent.  Sending the digit's parity reaches the oracle; sending
the colour reaches 2 (half); no communication gets 0.
"""

from __future__ import annotations

import torch
from torch import Tensor

from protocolscope.errors import require
from protocolscope.games.base import FeatureSpec, GameBatch, OptionSpec, StateSpec
from protocolscope.games.mnist_game import TwoAgentMnistGame

#: expected episode reward of the oracle (module docstring)
ORACLE_REWARD = 4.0


def colour_digit_reward(actions: Tensor, colours: Tensor, digits: Tensor) -> Tensor:
    """The cooperative reward r(1) + r(2) for (B, 2) actions, colours and digits."""
    parity = digits % 2
    other_parity, other_colour = parity.flip(1), colours.flip(1)
    big = 1 - 2 * ((actions + colours + other_parity) % 2)
    small = 1 - 2 * ((actions + parity + other_colour) % 2)
    return (2 * big + small).sum(dim=1).float()


class ColourDigit(TwoAgentMnistGame):
    name = "colour-digit"
    description = "Colour-Digit MNIST: share the digit's parity (reward 4) or its colour (2)."
    options = (
        OptionSpec("n_steps", 2, "steps per episode (>= 2); actions count on the last"),
        OptionSpec("message_bits", 1, "bits each agent sends per step (1..16)"),
        OptionSpec("mnist_dir", None, "directory of MNIST IDX files; default: embedded"),
        OptionSpec("pixel_scale", 1.0, "pixels in [0, pixel_scale]; 255: raw bytes (the "
                                       "original)"),
        OptionSpec("first_actions", "zero", "the steps before the last allow action 'zero' "
                                            "only, or 'all' (unrewarded; the original)"),
    )
    n_actions = 2
    obs_shape = (2, 28, 28)

    def __init__(self, n_steps: int = 2, message_bits: int = 1, mnist_dir: str | None = None,
                 pixel_scale: float = 1.0, first_actions: str = "zero"):
        super().__init__(n_steps, message_bits, mnist_dir, pixel_scale)
        require(first_actions in ("zero", "all"),
                f"{self.name}: first_actions must be 'zero' or 'all', got {first_actions!r}")
        self.first_actions = first_actions

    def reset(self, batch_size: int, generator: torch.Generator, split: str = "train") -> GameBatch:
        batch = self._new_mnist_batch(batch_size, generator, split)
        batch.state["colours"] = torch.randint(0, 2, (batch_size, 2), generator=generator)
        return batch

    def observe(self, batch: GameBatch, t: int) -> Tensor:
        grey = self._images(batch, self._split(batch))  # (B, 2, 1, 28, 28)
        colour = torch.nn.functional.one_hot(batch.state["colours"], 2).float()
        return grey * colour.view(batch.size, 2, 2, 1, 1)

    def action_mask(self, batch: GameBatch, t: int) -> Tensor:
        mask = torch.zeros(batch.size, 2, 2, dtype=torch.bool)
        mask[..., 0] = True
        if t == self.n_steps - 1 or self.first_actions == "all":
            mask[..., 1] = True
        return mask

    def step(
        self, batch: GameBatch, t: int, actions: Tensor, messages: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        self._record(batch, t, messages)
        last = t == self.n_steps - 1
        if last:
            reward = colour_digit_reward(actions, batch.state["colours"], batch.state["digits"])
        else:
            reward = torch.zeros(batch.size)
        return self._fixed_length_end(batch, last, reward)

    def oracle_reward(self) -> float:
        return ORACLE_REWARD

    def state_specs(self) -> tuple[StateSpec, ...]:
        return (*super().state_specs(),
                StateSpec("colours", (2,), n_values=2, help="each agent's colour"))

    def feature_specs(self) -> tuple[FeatureSpec, ...]:
        return (*super().feature_specs(),
                FeatureSpec("colour", n_values=2, help="the agent's colour"))
