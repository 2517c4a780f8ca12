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

from typing import Any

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


#: what a Colour-Digit sender's message can reveal about it (:func:`colour_digit_value`)
REVEALS = ("none", "colour", "parity", "both")


def colour_digit_value(sent0: str, sent1: str) -> float:
    """Best normalised Colour-Digit reward when agent 0's message reveals ``sent0`` about
    it and agent 1's reveals ``sent1`` (each one of ``"none"``, ``"colour"``, ``"parity"``,
    ``"both"``, the verdicts of
    :func:`protocolscope.analysis.codes.colour_digit_protocol`).

    Each agent's reward term depends only on its own action, so the best joint policy
    lets each agent pick, for every combination of what it sees (its colour and parity)
    and what it is told, the action with the higher reward summed over the worlds it
    cannot tell apart.  The 16 worlds (two colours, two parities per agent) are equally
    likely; the reward is the game's own ``colour_digit_reward`` and the result is
    divided by the oracle's (``ORACLE_REWARD``, 4).  Both agents sending their parity
    give 1.0 (the optimal protocol), both sending their colour 0.5, one of each 0.75,
    silence 0.
    """
    for name, sent in (("sent0", sent0), ("sent1", sent1)):
        require(sent in REVEALS, f"{name} must be one of {', '.join(REVEALS)}, got {sent!r}")
    # worlds: columns (colour, parity) of agent 0, then of agent 1
    worlds = torch.cartesian_prod(*[torch.tensor([0, 1])] * 4)
    colours, digits = worlds[:, [0, 2]], worlds[:, [1, 3]]

    def told(partner: int, sent: str) -> torch.Tensor:
        keep = {"none": [], "colour": [0], "parity": [1], "both": [0, 1]}[sent]
        return worlds[:, [2 * partner + k for k in keep]]

    def reward_if(agent: int, u: int) -> torch.Tensor:
        # the other agent's action is held at 0: its reward term does not depend on ours
        acts = torch.zeros(len(worlds), 2, dtype=torch.long)
        acts[:, agent] = u
        return colour_digit_reward(acts, colours, digits)

    actions = torch.zeros(len(worlds), 2, dtype=torch.long)
    for agent, partner, sent in ((0, 1, sent1), (1, 0, sent0)):
        info = torch.cat([worlds[:, 2 * agent:2 * agent + 2], told(partner, sent)], dim=1)
        value = torch.stack([reward_if(agent, 0), reward_if(agent, 1)], dim=1)
        for key in info.unique(dim=0):
            rows = (info == key).all(dim=1)
            actions[rows, agent] = int(value[rows].sum(0).argmax())
    return float(colour_digit_reward(actions, colours, digits).mean()) / ORACLE_REWARD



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
        OptionSpec("observation", "pixels", "'pixels' (the coloured MNIST image) or "
                                            "'symbols' (the digit and the colour one-hot: "
                                            "the game without perception)"),
    )
    n_actions = 2
    obs_shape = (2, 28, 28)

    def __init__(self, n_steps: int = 2, message_bits: int = 1, mnist_dir: str | None = None,
                 pixel_scale: float = 1.0, first_actions: str = "zero",
                 observation: str = "pixels"):
        super().__init__(n_steps, message_bits, mnist_dir, pixel_scale)
        require(first_actions in ("zero", "all"),
                f"{self.name}: first_actions must be 'zero' or 'all', got {first_actions!r}")
        require(observation in ("pixels", "symbols"),
                f"{self.name}: observation must be 'pixels' or 'symbols', got {observation!r}")
        self.first_actions = first_actions
        self.observation = observation
        if observation == "symbols":  # a float vector through the task MLP, as MPE's
            self.obs_kind, self.obs_shape = "vector", (12,)

    def reset(self, batch_size: int, generator: torch.Generator, split: str = "train") -> GameBatch:
        batch = self._new_mnist_batch(batch_size, generator, split)
        batch.state["colours"] = torch.randint(0, 2, (batch_size, 2), generator=generator)
        return batch

    def observe(self, batch: GameBatch, t: int) -> Tensor:
        colour = torch.nn.functional.one_hot(batch.state["colours"], 2).float()
        if self.observation == "symbols":  # (B, 2, 12): digit one-hot, then colour one-hot
            digit = torch.nn.functional.one_hot(batch.state["digits"], 10).float()
            return torch.cat([digit, colour], dim=-1)
        grey = self._images(batch, self._split(batch))  # (B, 2, 1, 28, 28)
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

    def record_facts(self) -> dict[str, Any]:
        # what each pair of verdicts is worth, for the analyses of a record (16 entries)
        return {"reveal_values": {f"{a},{b}": colour_digit_value(a, b)
                                  for a in REVEALS for b in REVEALS}}

    def state_specs(self) -> tuple[StateSpec, ...]:
        return (*super().state_specs(),
                StateSpec("colours", (2,), n_values=2, help="each agent's colour"))

    def feature_specs(self) -> tuple[FeatureSpec, ...]:
        return (*super().feature_specs(),
                FeatureSpec("colour", n_values=2, help="the agent's colour"))
