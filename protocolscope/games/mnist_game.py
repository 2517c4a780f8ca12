"""What the two MNIST games share: drawing digits from a split and routing messages."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor

from protocolscope.errors import require
from protocolscope.games.base import FeatureSpec, Game, GameBatch, StateSpec, swap_two_agents
from protocolscope.games.mnist import MNIST, load_mnist


class TwoAgentMnistGame(Game):
    """Two agents, one MNIST digit each; each receives the other's previous message."""

    n_agents = 2
    obs_kind = "image"
    static_observation = True

    def __init__(self, n_steps: int, message_bits: int, mnist_dir: str | None,
                 pixel_scale: float = 1.0) -> None:
        require(
            isinstance(n_steps, int) and n_steps >= 2,
            f"{self.name}: n_steps must be an integer >= 2, got {n_steps!r}",
        )
        require(
            isinstance(message_bits, int) and 1 <= message_bits <= 16,
            f"{self.name}: message_bits must be an integer in 1..16, got {message_bits!r}",
        )
        require(isinstance(pixel_scale, (int, float)) and not isinstance(pixel_scale, bool)
                and 0 < pixel_scale < float("inf"),
                f"{self.name}: pixel_scale must be a number > 0, got {pixel_scale!r}")
        self.n_steps = n_steps
        self.message_bits = message_bits
        self.pixel_scale = float(pixel_scale)
        self.mnist_dir = mnist_dir
        self._data: MNIST | None = None

    @property
    def data(self) -> MNIST:
        """The digits, loaded on first use (see :func:`protocolscope.games.mnist.load_mnist`)."""
        if self._data is None:
            self._data = load_mnist(self.mnist_dir)
        return self._data

    def _draw_digits(self, batch: GameBatch, split: str) -> None:
        images, labels = self.data.split(split)
        index = torch.randint(0, len(labels), (batch.size, 2), generator=batch.generator)
        batch.state["image_index"] = index
        batch.state["digits"] = labels[index]

    def _images(self, batch: GameBatch, split: str) -> Tensor:
        """(B, 2, 1, 28, 28) float images in [0, pixel_scale]: [0, 1] by default, the
        raw bytes 0..255 with ``pixel_scale=255`` (the original's mnist package, which
        game/ColorDigit.lua copies unscaled)."""
        images, _ = self.data.split(split)
        pixels = images[batch.state["image_index"]].unsqueeze(2).float()
        if self.pixel_scale == 255.0:
            return pixels
        return pixels.div_(255.0) if self.pixel_scale == 1.0 else pixels.mul_(
            self.pixel_scale / 255.0)

    def receive(self, batch: GameBatch, t: int, sent: Tensor | None) -> Tensor:
        if t == 0 or sent is None:
            return torch.zeros(batch.size, 2, self.message_bits)
        return swap_two_agents(sent)

    def _record(self, batch: GameBatch, t: int, messages: Tensor | None) -> None:
        if messages is not None:
            batch.state["messages"][:, t] = messages.detach().float()

    def _new_mnist_batch(
        self, batch_size: int, generator: torch.Generator, split: str
    ) -> GameBatch:
        batch = self._new_batch(batch_size, generator, split)
        self._draw_digits(batch, split)
        batch.state["messages"] = torch.zeros(batch_size, self.n_steps, 2, self.message_bits)
        return batch

    @staticmethod
    def _split(batch: GameBatch) -> str:
        return batch.split  # a Python string, not a tensor: the compiled epoch traces it

    # ------------------------------------------------------- descriptions for analysis
    def state_specs(self) -> tuple[StateSpec, ...]:
        return (StateSpec("image_index", (2,), discrete=True,
                          help="each agent's MNIST image in its split"),
                StateSpec("digits", (2,), n_values=10, help="each agent's digit"))

    def feature_specs(self) -> tuple[FeatureSpec, ...]:
        return (FeatureSpec("digit", n_values=10, help="the agent's digit"),
                FeatureSpec("parity", n_values=2, help="its digit's parity"))

    def features(
        self,
        state: Mapping[str, np.ndarray],
        shape: tuple[int, int, int],
        observations: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        e, t, n = shape
        feats: dict[str, np.ndarray] = {}
        if n != 2:
            return feats
        for key, name in (("digits", "digit"), ("colours", "colour")):
            value = np.asarray(state.get(key, np.zeros((0,))))
            if value.shape == (e, 2):
                feats[name] = np.broadcast_to(value.astype(np.int64)[:, None, :], (e, t, n))
            if name == "digit" and name in feats:
                feats["parity"] = feats["digit"] % 2
        return feats

    def received_from(
        self, state: Mapping[str, np.ndarray], alive: np.ndarray, n_agents: int
    ) -> np.ndarray | None:
        """Each agent hears the other's previous-step message."""
        e, t = alive.shape
        if n_agents != 2:
            return None
        routing = np.full((e, t, 2), -1, dtype=np.int64)
        routing[:, 1:, 0], routing[:, 1:, 1] = 1, 0
        return np.where(alive[:, :, None], routing, -1)
