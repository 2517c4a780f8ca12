"""The Lewis signalling game (Lewis 1969): name an object in a few bits.

A speaker (agent 0) sees one of ``n_objects`` objects, uniformly at random, and sends
``message_bits`` bits at step 0; the listener (agent 1) sees nothing but that message,
which it receives at step 1, where it picks an object (action ``0 .. n_objects - 1``).
The reward, given at step 1, is 1 when the listener picks the speaker's object and 0
otherwise.  At step 0 only action 0 is legal for both, and the speaker's only action at
step 1 is 0 as well.  The oracle, a listener that sees the object, gets 1; so does the best
protocol when ``2**message_bits >= n_objects`` (with fewer messages than objects it gets
``2**message_bits / n_objects``); a listener that hears nothing gets ``1 / n_objects``.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor

from protocolscope.errors import require
from protocolscope.games.base import FeatureSpec, Game, GameBatch, OptionSpec, StateSpec

SPEAKER, LISTENER = 0, 1


class Lewis(Game):
    name = "lewis"
    description = "Lewis signalling game: a speaker names one of N objects in k bits."
    options = (
        OptionSpec("n_objects", 4, "objects the speaker may see (2..1024)"),
        OptionSpec("message_bits", 2, "bits of the speaker's message (1..16)"),
    )
    n_agents = 2
    n_steps = 2
    obs_kind = "discrete"

    def __init__(self, n_objects: int = 4, message_bits: int = 2) -> None:
        require(isinstance(n_objects, int) and 2 <= n_objects <= 1024,
                f"lewis: n_objects must be an integer in 2..1024, got {n_objects!r}")
        require(isinstance(message_bits, int) and 1 <= message_bits <= 16,
                f"lewis: message_bits must be an integer in 1..16, got {message_bits!r}")
        self.n_objects = n_objects
        self.message_bits = message_bits
        self.n_actions = n_objects
        self.obs_size = n_objects + 1  # the listener's observation is always n_objects

    def reset(self, batch_size: int, generator: torch.Generator, split: str = "train") -> GameBatch:
        batch = self._new_batch(batch_size, generator, split)
        batch.state["object"] = torch.randint(0, self.n_objects, (batch_size,), generator=generator)
        batch.state["messages"] = torch.zeros(batch_size, 2, 2, self.message_bits)
        return batch

    def observe(self, batch: GameBatch, t: int) -> Tensor:
        unseen = torch.full_like(batch.state["object"], self.n_objects)
        return torch.stack([batch.state["object"], unseen], dim=1)

    def receive(self, batch: GameBatch, t: int, sent: Tensor | None) -> Tensor:
        silent = torch.zeros(batch.size, 2, self.message_bits)
        if t == 0 or sent is None:
            return silent
        return torch.stack([silent[:, SPEAKER], sent[:, SPEAKER]], dim=1)

    def action_mask(self, batch: GameBatch, t: int) -> Tensor:
        mask = torch.zeros(batch.size, 2, self.n_objects, dtype=torch.bool)
        mask[..., 0] = True
        if t == 1:
            mask[:, LISTENER] = True
        return mask

    def step(
        self, batch: GameBatch, t: int, actions: Tensor, messages: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        if messages is not None:
            batch.state["messages"][:, t] = messages.detach().float()
        last = t == 1
        if last:
            reward = (actions[:, LISTENER] == batch.state["object"]).float()
        else:
            reward = torch.zeros(batch.size)
        return self._fixed_length_end(batch, last, reward)

    def oracle_reward(self) -> float:
        return 1.0

    # ------------------------------------------------------- descriptions for analysis
    def state_specs(self) -> tuple[StateSpec, ...]:
        return (StateSpec("object", (), n_values=self.n_objects, help="the speaker's object"),)

    def feature_specs(self) -> tuple[FeatureSpec, ...]:
        return (FeatureSpec("object", n_values=self.n_objects,
                            help="the object the agent sees (-1: the listener sees none)"),)

    def features(
        self,
        state: Mapping[str, np.ndarray],
        shape: tuple[int, int, int],
        observations: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        e, t, n = shape
        seen = np.asarray(state.get("object", np.zeros((0,))))
        if n != 2 or seen.shape != (e,):
            return {}
        both = np.stack([seen.astype(np.int64), np.full(e, -1)], axis=1)
        return {"object": np.broadcast_to(both[:, None, :], (e, t, n))}

    def received_from(
        self, state: Mapping[str, np.ndarray], alive: np.ndarray, n_agents: int
    ) -> np.ndarray | None:
        """The listener hears the speaker at step 1."""
        e, t = alive.shape
        if n_agents != 2 or t < 2:
            return None
        routing = np.full((e, t, 2), -1, dtype=np.int64)
        routing[:, 1, LISTENER] = SPEAKER
        return routing
