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
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from protocolscope.errors import require
from protocolscope.streams import rand


@dataclass
class GameBatch:
    """The state of ``size`` parallel episodes of one game."""

    size: int
    generator: torch.Generator
    done: Tensor  # (B,) bool: the episode has ended
    state: dict[str, Tensor] = field(default_factory=dict)  # the hidden state, for analysis
    split: str = "train"  # the data split the episodes draw from ("train" or "test")


@dataclass(frozen=True)
class OptionSpec:
    """One option of a game, as ``protocolscope games`` lists it."""

    name: str
    default: Any
    help: str


@dataclass(frozen=True)
class StateSpec:
    """One entry of the hidden state that an episode record keeps (``Episodes.state``).

    ``shape`` is per episode, after the leading episode axis; an entry with ``per_step``
    starts with the step axis (its value on each step, as the switch riddle's room).
    ``n_values`` is the number of distinct values of a ``discrete`` entry, when known.
    """

    name: str
    shape: tuple[int, ...]
    discrete: bool = True
    n_values: int | None = None
    per_step: bool = False
    help: str = ""


@dataclass(frozen=True)
class FeatureSpec:
    """One feature of each agent at each step (``Episodes.features``, (E, T, n)).

    What agent ``a`` knows or is at step ``t`` (its digit, its colour, whether it is in the
    room): the candidate meanings of its messages.  ``observed=False`` marks a feature no
    agent observes (the switch riddle's number of distinct visitors so far).
    """

    name: str
    observed: bool = True
    discrete: bool = True
    n_values: int | None = None
    help: str = ""


class Game(ABC):
    """Rules of a cooperative communication game, applied to a batch of episodes.

    Besides the rules, a game describes itself to the analyses (docs/extending.md): its
    hidden state (:meth:`state_specs`, :meth:`record_state`), each agent's features
    (:meth:`feature_specs`, :meth:`features`) and who hears whom (:meth:`heard`).  Every
    one of those has a default that works for a game that defines only the rules.
    """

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

    # ------------------------------------------------------- descriptions for analysis
    def said(self, batch: GameBatch, t: int, messages: Tensor) -> Tensor:
        """(B, n, bits) what the agents said at step ``t``, as a record keeps it, given the
        ``messages`` their networks sent (called after :meth:`step`): those, unless the
        game speaks for them (:class:`~protocolscope.games.parallel_env.ParallelEnvGame`'s
        scripted speakers)."""
        return messages

    def heard(self, batch: GameBatch, t: int) -> Tensor:
        """(B, n, n) bool: ``heard[b, r, s]``, receiver ``r`` gets sender ``s``'s message
        of step ``t - 1`` at step ``t``.

        The default finds it from :meth:`receive`, which is linear in what was sent: each
        sender in turn sends all ones, everyone else zeros, and a receiver hears it when
        what it gets differs from what it gets when nobody sends anything (``n + 1`` calls
        of ``receive``).  A game may override it with its routing rule.
        """
        b, n, bits = batch.size, self.n_agents, self.message_bits
        silent = self.receive(batch, t, torch.zeros(b, n, bits))
        probes = []
        for sender in range(n):  # n calls, each over the whole batch
            sent = torch.zeros(b, n, bits)
            sent[:, sender] = 1.0
            probes.append((self.receive(batch, t, sent) != silent).any(dim=-1))
        return torch.stack(probes, dim=-1)

    def record_state(self, batch: GameBatch) -> dict[str, Tensor]:
        """The hidden state an episode record keeps, each entry batch-first.

        The default keeps every batch-first tensor of ``batch.state`` but ``"messages"``
        (the record holds the messages itself).  A state that changes over the episode is
        kept as its trajectory, (B, T, ...), as the switch riddle keeps its room.
        """
        return {k: v for k, v in batch.state.items()
                if k != "messages" and v.dim() >= 1 and v.shape[0] == batch.size}

    def record_facts(self) -> dict[str, Any]:
        """Facts about the game's rules that analyses of its records may need, as plain
        JSON values; a record keeps them in ``meta["facts"]`` so reading it never needs the
        game.  The default: none."""
        return {}

    def state_specs(self) -> tuple[StateSpec, ...]:
        """What :meth:`record_state` holds.  The default reads it off a one-episode batch."""
        state = self.record_state(self.reset(1, torch.Generator().manual_seed(0), "test"))
        return tuple(StateSpec(k, tuple(v.shape[1:]), discrete=not v.is_floating_point())
                     for k, v in state.items())

    def feature_specs(self) -> tuple[FeatureSpec, ...]:
        """The features :meth:`features` gives; the first is the meaning a protocol of this
        game should carry (``message_state_information``'s default).  The default: a game
        with discrete observations describes each agent by its ``"observation"``."""
        if self.obs_kind != "discrete":
            return ()
        return (FeatureSpec("observation", n_values=self.obs_size or None,
                            help="what the agent observes at the step"),)

    def features(
        self,
        state: Mapping[str, np.ndarray],
        shape: tuple[int, int, int],
        observations: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """Each agent's features, (E, T, n) or (E, T, n, k) arrays, from a record.

        Parameters
        ----------
        state : mapping of str to numpy.ndarray
            The record's hidden state (:meth:`record_state`, as numpy arrays).
        shape : (int, int, int)
            The record's (episodes E, steps T, agents n).
        observations : numpy.ndarray, optional
            (E, T, n) the discrete observations, when the record was played (a rollout
            records them; an older file or a hand-built record has none).

        Returns
        -------
        dict of str to numpy.ndarray
            One array per name of :meth:`feature_specs` that the record allows (empty when
            it holds too little: a feature is left out, never guessed).
        """
        if self.obs_kind != "discrete" or observations is None:
            return {}
        return {"observation": np.asarray(observations)}

    def received_from(
        self, state: Mapping[str, np.ndarray], alive: np.ndarray, n_agents: int
    ) -> np.ndarray | None:
        """(E, T, n) the sender each agent hears at each step (-1: none), from the hidden
        state alone, for records made without a rollout (files of schema 1, hand-built
        ones); None when the state does not say.  Rollouts record :meth:`heard` instead."""
        return None

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _fixed_length_end(batch: GameBatch, last: bool, reward: Tensor) -> tuple[Tensor, Tensor]:
        """``step``'s (reward, terminal) in a game of fixed length: every running episode
        ends at the ``last`` step, and is marked done."""
        terminal = torch.full((batch.size,), last) & ~batch.done
        batch.done = batch.done | terminal
        return reward, terminal

    def _new_batch(self, batch_size: int, generator: torch.Generator, split: str) -> GameBatch:
        require(
            isinstance(batch_size, int) and batch_size > 0,
            f"batch size must be a positive integer, got {batch_size!r}",
        )
        require(split in ("train", "test"), f"split must be 'train' or 'test', got {split!r}")
        return GameBatch(
            size=batch_size, generator=generator, done=torch.zeros(batch_size, dtype=torch.bool),
            split=split)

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
                     done=torch.cat([b.done for b in batches]), state=state, split=first.split)


def swap_two_agents(sent: Tensor) -> Tensor:
    """Route messages in a two-agent game: each agent receives the other's."""
    return sent.flip(1)


def sample_legal(mask: Tensor, generator: torch.Generator) -> Tensor:
    """A uniformly random legal action for every (episode, agent) of a (B, n, |U|) mask."""
    scores = rand(mask.shape, generator).masked_fill_(~mask, -1.0)
    return scores.argmax(dim=-1)
