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

from collections.abc import Mapping
from math import comb

import numpy as np
import torch
from torch import Tensor

from protocolscope.errors import require
from protocolscope.games.base import FeatureSpec, Game, GameBatch, OptionSpec, StateSpec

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

    # ------------------------------------------------------- descriptions for analysis
    def record_state(self, batch: GameBatch) -> dict[str, Tensor]:
        """``in_room``: (B, T) who is in the room each day; ``visited``: (B, T, n)."""
        return {"in_room": batch.state["room"], "visited": batch.state["visited"]}

    def state_specs(self) -> tuple[StateSpec, ...]:
        n, steps = self.n_agents, self.n_steps
        return (StateSpec("in_room", (steps,), n_values=n, per_step=True,
                          help="the prisoner in the room each day"),
                StateSpec("visited", (steps, n), n_values=2, per_step=True,
                          help="who has been in the room so far, today included"))

    def feature_specs(self) -> tuple[FeatureSpec, ...]:
        return (FeatureSpec("n_visited", observed=False, n_values=self.n_agents,
                            help="distinct prisoners in the room so far, today included"),
                FeatureSpec("visited_before", n_values=2,
                            help="the agent was in the room on an earlier day"),
                FeatureSpec("in_room", n_values=2, help="the agent is in the room today"),
                FeatureSpec("day", n_values=self.n_steps, help="the day, 1-based"))

    def features(
        self,
        state: Mapping[str, np.ndarray],
        shape: tuple[int, int, int],
        observations: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        room = _room(state, shape)
        if room is None:
            return {}
        e, t, n = shape
        onehot = room[..., None] == np.arange(n)
        seen = np.maximum.accumulate(onehot, axis=1)
        before = np.concatenate([np.zeros((e, 1, n), bool), seen[:, :-1]], axis=1)
        return {"in_room": onehot.astype(np.int64),
                "day": np.broadcast_to(np.arange(1, t + 1)[None, :, None], (e, t, n)),
                "visited_before": before.astype(np.int64),
                "n_visited": np.broadcast_to(seen.sum(axis=2)[..., None], (e, t, n))}

    def received_from(
        self, state: Mapping[str, np.ndarray], alive: np.ndarray, n_agents: int
    ) -> np.ndarray | None:
        """The agent in the room on day ``t >= 1`` hears the bulb left by day ``t - 1``'s."""
        e, t = alive.shape
        room = _room(state, (e, t, n_agents))
        if room is None:
            return None
        routing = np.full((e, t, n_agents), -1, dtype=np.int64)
        rows, days = np.nonzero(alive[:, 1:])
        routing[rows, days + 1, room[rows, days + 1]] = room[rows, days]
        return routing


def _room(state: Mapping[str, np.ndarray], shape: tuple[int, int, int]) -> np.ndarray | None:
    """(E, T) the prisoner in the room each day, from ``in_room`` (indices or one-hot)."""
    if "in_room" not in state:
        return None
    room = np.asarray(state["in_room"])
    room = room.argmax(axis=-1) if room.ndim == 3 else room
    return room.astype(np.int64) if room.shape == shape[:2] else None
