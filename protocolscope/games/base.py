"""The common interface of the batched games.

A game holds the rules only; the state of a batch of ``B`` episodes lives in a
:class:`GameBatch`.  The trainer drives every game with the same loop::

    batch = game.reset(B, generator)
    sent = None
    for t in range(game.n_steps):
        obs = game.observe(batch, t)            # (B, n) long or (B, n, C, 28, 28) float
        incoming = game.receive(batch, t, sent)  # (B, n, bits), differentiable in ``sent``
        mask = game.action_mask(batch, t)        # (B, n, |U|) bool
        ...                                      # network: actions (B, n), messages (B, n, bits)
        reward, terminal = game.step(batch, t, actions, messages)
        sent = messages

Every method works on whole tensors: no Python loop over episodes or agents.
``step`` returns zero reward for episodes that had already ended; the trainer
masks their later steps out of the loss.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from torch import Tensor

from protocolscope.errors import require


@dataclass
class GameBatch:
    """The state of ``size`` parallel episodes of one game."""

    size: int
    generator: torch.Generator
    done: Tensor  # (B,) bool: the episode has ended
    state: dict[str, Tensor] = field(default_factory=dict)  # the hidden state, for analysis


@dataclass(frozen=True)
class OptionSpec:
    """One option of a game, as ``protocolscope games`` lists it."""

    name: str
    default: Any
    help: str


class Game(ABC):
    """Rules of a cooperative communication game, applied to a batch of episodes."""

    name: ClassVar[str]
    description: ClassVar[str]
    options: ClassVar[tuple[OptionSpec, ...]]

    n_agents: int
    n_steps: int
    n_actions: int
    message_bits: int
    #: "discrete": observations are integers in ``range(obs_size)``;
    #: "image": observations are float images of shape ``obs_shape``.
    obs_kind: str
    obs_size: int = 0
    obs_shape: tuple[int, ...] = ()
    #: the observation is the same at every step of an episode (the MNIST games),
    #: so a network may embed it once per episode
    static_observation: bool = False

    @abstractmethod
    def reset(self, batch_size: int, generator: torch.Generator, split: str = "train") -> GameBatch:
        """Start ``batch_size`` episodes; ``split`` picks the data split (MNIST games)."""

    @abstractmethod
    def observe(self, batch: GameBatch, t: int) -> Tensor:
        """Each agent's private observation at step ``t``."""

    @abstractmethod
    def receive(self, batch: GameBatch, t: int, sent: Tensor | None) -> Tensor:
        """Messages each agent receives at step ``t``, given those ``sent`` at ``t-1``.

        ``sent`` is (B, n, bits) or None at ``t = 0``; the result is (B, n, bits) and
        is a linear function of ``sent``, so gradients flow through it (DIAL).
        """

    @abstractmethod
    def action_mask(self, batch: GameBatch, t: int) -> Tensor:
        """(B, n, |U|) bool: which environment actions are legal at step ``t``."""

    @abstractmethod
    def step(
        self, batch: GameBatch, t: int, actions: Tensor, messages: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Apply ``actions`` (B, n) at step ``t``; return (reward (B,), terminal (B,) bool).

        ``messages`` (B, n, bits), when given, are recorded in the hidden state;
        they never change the environment (the channel is ``receive``'s job).
        """

    @abstractmethod
    def oracle_reward(self) -> float:
        """Expected total episode reward of the best policy that sees the true state."""

    # ------------------------------------------------------------------ helpers
    def _new_batch(self, batch_size: int, generator: torch.Generator, split: str) -> GameBatch:
        require(
            isinstance(batch_size, int) and batch_size > 0,
            f"batch size must be a positive integer, got {batch_size!r}",
        )
        require(split in ("train", "test"), f"split must be 'train' or 'test', got {split!r}")
        return GameBatch(
            size=batch_size, generator=generator, done=torch.zeros(batch_size, dtype=torch.bool)
        )

    def config(self) -> dict[str, Any]:
        """The options that rebuild this game with :func:`protocolscope.make_game`."""
        return {spec.name: getattr(self, spec.name) for spec in self.options}

    def __repr__(self) -> str:
        opts = ", ".join(f"{k}={v!r}" for k, v in self.config().items())
        return f"make_game({self.name!r}, {opts})"


def concat_batches(batches: list[GameBatch]) -> GameBatch:
    """One batch of all episodes of ``batches``, in order (a population's members).

    Every per-episode tensor of the hidden state is batch-first and is concatenated;
    a 0-d entry (a per-batch flag) must agree and is kept once.  The generator is the
    first batch's: games draw only in ``reset``.
    """
    first = batches[0]
    state = {}
    for key, value in first.state.items():
        if value.dim() == 0:
            require(all(torch.equal(b.state[key], value) for b in batches),
                    f"batches disagree on {key!r}")
            state[key] = value
        else:
            state[key] = torch.cat([b.state[key] for b in batches])
    return GameBatch(size=sum(b.size for b in batches), generator=first.generator,
                     done=torch.cat([b.done for b in batches]), state=state)


def swap_two_agents(sent: Tensor) -> Tensor:
    """Route messages in a two-agent game: each agent receives the other's."""
    return sent.flip(1)


def sample_legal(mask: Tensor, generator: torch.Generator) -> Tensor:
    """A uniformly random legal action for every (episode, agent) of a (B, n, |U|) mask."""
    scores = torch.rand(mask.shape, generator=generator).masked_fill_(~mask, -1.0)
    return scores.argmax(dim=-1)


def random_policy_reward(game: Game, n_episodes: int = 1000, seed: int = 0) -> float:
    """Mean episode reward of agents that act and signal uniformly at random."""
    require(
        isinstance(n_episodes, int) and n_episodes > 0,
        f"episodes must be a positive integer, got {n_episodes!r}",
    )
    gen = torch.Generator().manual_seed(seed)
    batch = game.reset(n_episodes, gen, split="test")
    total = torch.zeros(n_episodes)
    sent = None
    for t in range(game.n_steps):
        game.observe(batch, t)
        game.receive(batch, t, sent)
        actions = sample_legal(game.action_mask(batch, t), gen)
        sent = torch.randint(0, 2, (n_episodes, game.n_agents, game.message_bits), generator=gen)
        reward, _ = game.step(batch, t, actions, sent.float())
        total += reward
    return float(total.mean())
