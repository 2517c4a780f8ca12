"""The parity game of Appendix B: the smallest game that needs communication.

Agent 1 sees a random bit ``s^1`` and sends one bit on step 1; agent 2 sees
``s^2``, receives agent 1's bit on step 2 and takes ``u^2`` in {0, 1}.  The reward,
given on step 2, is ``(-1)^(s^1 + s^2 + u^2)``: +1 when ``u^2 = s^1 xor s^2``.
Agent 1 never acts (only action 0 is legal for it) and agent 2 acts only on step 2.
The oracle gets 1; without communication the best expected reward is 0.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor

from protocolscope.games.base import FeatureSpec, Game, GameBatch, StateSpec


class Parity(Game):
    name = "parity"
    description = "Appendix B: agent 2 must output s1 xor s2; only agent 1 knows s1."
    options = ()
    n_agents = 2
    n_steps = 2
    n_actions = 2
    message_bits = 1
    obs_kind = "discrete"
    obs_size = 2

    def reset(self, batch_size: int, generator: torch.Generator, split: str = "train") -> GameBatch:
        batch = self._new_batch(batch_size, generator, split)
        batch.state["bits"] = torch.randint(0, 2, (batch_size, 2), generator=generator)
        batch.state["messages"] = torch.zeros(batch_size, 2, 2, 1)
        return batch

    def observe(self, batch: GameBatch, t: int) -> Tensor:
        return batch.state["bits"]

    def receive(self, batch: GameBatch, t: int, sent: Tensor | None) -> Tensor:
        incoming = torch.zeros(batch.size, 2, 1) if sent is None else torch.zeros_like(sent)
        if t == 0 or sent is None:
            return incoming
        # only agent 2 listens: (B, 2, bits) with row 1 = agent 1's message
        return torch.stack([incoming[:, 0], sent[:, 0]], dim=1)

    def action_mask(self, batch: GameBatch, t: int) -> Tensor:
        mask = torch.zeros(batch.size, 2, 2, dtype=torch.bool)
        mask[..., 0] = True
        if t == 1:
            mask[:, 1, 1] = True
        return mask

    def step(
        self, batch: GameBatch, t: int, actions: Tensor, messages: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        if messages is not None:
            batch.state["messages"][:, t] = messages.detach().float()
        last = t == 1
        if last:
            s = batch.state["bits"]
            reward = 1.0 - 2.0 * ((s[:, 0] + s[:, 1] + actions[:, 1]) % 2).float()
        else:
            reward = torch.zeros(batch.size)
        return self._fixed_length_end(batch, last, reward)

    def oracle_reward(self) -> float:
        return 1.0

    # ------------------------------------------------------- descriptions for analysis
    def state_specs(self) -> tuple[StateSpec, ...]:
        return (StateSpec("bits", (2,), n_values=2, help="s^1 and s^2"),)

    def feature_specs(self) -> tuple[FeatureSpec, ...]:
        return (FeatureSpec("bit", n_values=2, help="the agent's own bit s^a"),)

    def features(
        self,
        state: Mapping[str, np.ndarray],
        shape: tuple[int, int, int],
        observations: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        e, t, n = shape
        bits = np.asarray(state.get("bits", np.zeros((0,))))
        if n != 2 or bits.shape != (e, 2):
            return {}
        return {"bit": np.broadcast_to(bits.astype(np.int64)[:, None, :], (e, t, n))}

    def received_from(
        self, state: Mapping[str, np.ndarray], alive: np.ndarray, n_agents: int
    ) -> np.ndarray | None:
        """Agent 1 (index 1) hears agent 0's message at step 1."""
        e, t = alive.shape
        if n_agents != 2 or t < 2:
            return None
        routing = np.full((e, t, 2), -1, dtype=np.int64)
        routing[:, 1, 1] = 0
        return np.where(alive[:, :, None], routing, -1)
