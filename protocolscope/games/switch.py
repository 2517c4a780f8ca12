"""The switch riddle (section 6.2 of the paper), for ``n`` agents.

Each day one agent, uniformly at random with replacement, is in the room.  Its
observation is 1, everyone else's is 0.  The bulb is a 1-bit message: the agent in
the room on day ``t`` receives the message sent on day ``t-1`` by the agent who was
in the room on day ``t-1`` (on day 1 it receives 0); agents outside the room receive
zeros and may only take "None" (action 0).  The agent in the room chooses "None" or
"Tell" (action 1).  The episode ends at the first Tell or after ``T`` days.  The
shared reward is +1 if every agent has been in the room (today included) when Tell
is said, -1 if not, 0 otherwise.
"""

from __future__ import annotations

from math import comb

import torch
from torch import Tensor

from protocolscope.errors import require
from protocolscope.games.base import Game, GameBatch, OptionSpec

NONE, TELL = 0, 1


class Switch(Game):
    name = "switch"
    description = "The switch riddle: n prisoners, one bulb, say Tell when all have visited."
    options = (
        OptionSpec("n_agents", 3, "number of prisoners (>= 2)"),
        OptionSpec("n_steps", None, "days per episode; default 4n - 6 (at least 1)"),
    )
    obs_kind = "discrete"
    obs_size = 2
    n_actions = 2
    message_bits = 1

    def __init__(self, n_agents: int = 3, n_steps: int | None = None) -> None:
        require(
            isinstance(n_agents, int) and n_agents >= 2,
            f"switch: n_agents must be an integer >= 2, got {n_agents!r}",
        )
        if n_steps is None:
            n_steps = max(4 * n_agents - 6, 1)
        require(
            isinstance(n_steps, int) and n_steps >= 1,
            f"switch: n_steps must be a positive integer, got {n_steps!r}",
        )
        self.n_agents = n_agents
        self.n_steps = n_steps

    def reset(self, batch_size: int, generator: torch.Generator, split: str = "train") -> GameBatch:
        batch = self._new_batch(batch_size, generator, split)
        n, steps = self.n_agents, self.n_steps
        room = torch.randint(0, n, (batch_size, steps), generator=generator)
        in_room = torch.nn.functional.one_hot(room, n).bool()  # (B, T, n)
        batch.state["room"] = room
        batch.state["in_room"] = in_room
        batch.state["visited"] = in_room.cummax(dim=1).values  # (B, T, n), today included
        batch.state["messages"] = torch.zeros(batch_size, steps, n, self.message_bits)
        return batch

    def observe(self, batch: GameBatch, t: int) -> Tensor:
        return batch.state["in_room"][:, t].long()

    def receive(self, batch: GameBatch, t: int, sent: Tensor | None) -> Tensor:
        b, n = batch.size, self.n_agents
        if t == 0 or sent is None:
            return torch.zeros(b, n, self.message_bits)
        prev = batch.state["room"][:, t - 1].view(b, 1, 1).expand(b, 1, sent.shape[-1])
        bulb = sent.gather(1, prev)  # (B, 1, bits): what yesterday's visitor left
        return batch.state["in_room"][:, t].unsqueeze(-1).to(sent.dtype) * bulb

    def action_mask(self, batch: GameBatch, t: int) -> Tensor:
        in_room = batch.state["in_room"][:, t]
        return torch.stack([torch.ones_like(in_room), in_room], dim=-1)

    def step(
        self, batch: GameBatch, t: int, actions: Tensor, messages: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        alive = ~batch.done
        tell = ((actions == TELL) & batch.state["in_room"][:, t]).any(dim=1) & alive
        all_visited = batch.state["visited"][:, t].all(dim=1)
        reward = torch.where(tell, torch.where(all_visited, 1.0, -1.0), 0.0)
        terminal = alive & (tell | (t == self.n_steps - 1))
        if messages is not None:
            batch.state["messages"][:, t] = messages.detach().float() * alive.view(-1, 1, 1)
        batch.done = batch.done | terminal
        return reward, terminal

    def oracle_reward(self) -> float:
        """P(every agent is in the room at least once in T days), by inclusion-exclusion."""
        n, steps = self.n_agents, self.n_steps
        return float(sum((-1) ** k * comb(n, k) * ((n - k) / n) ** steps for k in range(n + 1)))
