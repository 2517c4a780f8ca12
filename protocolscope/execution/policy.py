"""The policy contract: what plays an episode, and how the channel can be intervened on.

A :class:`Policy` is an *actor*, the game it plays and the channel its message outputs go
through.  The actor is called once per step for every agent of ``B`` episodes at once::

    scores, message_out, state = actor(obs, heard, prev_action, state, prev_message,
                                       task, step=t)

``obs`` is the game's observation (B, n, ...), ``heard`` what each agent hears (B, n,
bits), ``prev_action`` its previous action (B, n; ``n_actions`` before the first step),
``state`` its memory (``None`` at the first step, then what the actor returned),
``prev_message`` its own previous word (RIAL; else None) and ``task`` an embedding the
actor computed once per episode with ``actor.task_gates(obs)`` (image games; else None).
It returns the action scores (B, n, |U|: the legal action of highest score is played),
the message head's output (B, n, bits for DIAL's channel: bit = output > threshold) and
its new memory.  A trained C-Net is such an actor (:meth:`Policy.from_checkpoint`); so
is any object with that call, which is how another trainer's agents are played, ablated
and measured (docs/analysis.md).

:meth:`Policy.branch` asks the actor what it would score with other messages heard, from
the same memory (the counterfactuals of causal influence).  An :class:`Intervention`
changes what agents hear while an episode is played (:func:`protocolscope.execution.play.play`):
it replaces, zeros, permutes or flips the message of the agents that receive one, at
chosen steps.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, TypeAlias

import numpy as np
import torch
from torch import Tensor

from protocolscope.errors import require
from protocolscope.model.dru import DRU

if TYPE_CHECKING:
    from protocolscope.games.base import Game
    from protocolscope.runs.checkpoint import Checkpoint

#: what :class:`Intervention` can do to what a receiver hears
INTERVENTIONS = ("zero", "replace", "permute", "flip", "random")
#: an intervention's generator is derived from its seed with this tag, so that it never
#: replays the stream that drew the episodes (both would otherwise be seeded with ``seed``)
_INTERVENTION_STREAM = 0xAB1A7E


@dataclass
class Policy:
    """An actor playing ``game`` through ``method``'s channel (see the module docstring).

    Attributes
    ----------
    actor : callable
        The per-step call above.  Optional methods: ``stepper()`` (an actor prepared for
        one rollout), ``task_gates(obs)`` (image games), ``initial_state(B)`` (the zero
        memory, needed by :meth:`branch`), ``eval()``/``train()``/``training`` (a
        ``torch.nn.Module``), ``spec.population``.
    game : Game
        What it plays.
    method : str
        The channel of its message outputs (``"dial"``: thresholded at execution,
        ``"rial"``: a word index, ``"nocomm"``: silence; :mod:`protocolscope.algorithms`).
    dru : DRU
        DIAL's channel (its ``threshold`` and, for sampling with the training channel,
        its noise).
    name : str
        What to call it in reports.
    meta : dict
        Plain values kept in the records it plays (a checkpoint's path, epoch, sigma).
    """

    actor: Any
    game: Game
    method: str = "dial"
    dru: DRU = field(default_factory=DRU)
    name: str = "policy"
    meta: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_checkpoint(cls, checkpoint: Checkpoint, device: str = "cpu") -> Policy:
        """The policy of a loaded checkpoint: its C-Net (on ``device``: a copy there when
        it lives elsewhere), game and channel."""
        cfg = checkpoint.config
        policy = cls(actor=checkpoint.net, game=checkpoint.game, method=cfg.method,
                     dru=cfg.make_dru("discrete"), name=str(checkpoint.path),
                     meta={"checkpoint": str(checkpoint.path), "game": cfg.game,
                           "epoch": checkpoint.epoch, "sigma": cfg.sigma})
        return policy.on(device)

    def on(self, device: str) -> Policy:
        """This policy with a module actor on ``device`` (a copy there, when it lives
        elsewhere; a one-line error if this machine lacks the device)."""
        from protocolscope.model.device import network_on

        if not isinstance(self.actor, torch.nn.Module):
            return self
        actor, _ = network_on(self.actor, device)
        return self if actor is self.actor else replace(self, actor=actor)

    def branch(self, heard: Tensor, obs: Tensor, prev_action: Tensor, state: Any,
               prev_message: Tensor | None, task: Tensor | None, step: int) -> Tensor:
        """(K, B, n, |U|) the scores the actor gives with each of ``K`` versions of what
        is heard, (K, B, n, bits), from the same memory; the memory is not advanced.

        All ``K * B`` rows go through the actor in one call, copy-major.  That is exact
        for an actor whose rows do not interact (a C-Net in eval mode); an actor may
        define ``repeat_state(state, K)`` and ``repeat_task(task, K)`` for a memory laid
        out otherwise than the C-Net's (G, R, ...) groups.
        """
        k, b, n, bits = heard.shape
        actor = self.actor
        if state is None:
            state = actor.initial_state(b)
        repeat_state = getattr(actor, "repeat_state", None)
        repeat_task = getattr(actor, "repeat_task", None)
        states = (repeat_state(state, k) if repeat_state is not None
                  else tuple(_repeat_groups(x, k) for x in state))
        if task is not None:
            task = repeat_task(task, k) if repeat_task is not None else _repeat_groups(task, k)
        scores, _, _ = actor(
            _repeat_batch(obs, k), heard.reshape(k * b, n, bits), _repeat_batch(prev_action, k),
            states, None if prev_message is None else _repeat_batch(prev_message, k), task,
            step=step)
        return scores.reshape(k, b, n, -1)


def as_policy(source: Policy | Checkpoint) -> Policy:
    """``source`` itself if it is a :class:`Policy`, else a checkpoint's policy."""
    return source if isinstance(source, Policy) else Policy.from_checkpoint(source)


def _repeat_batch(x: Tensor, copies: int) -> Tensor:
    """(B, ...) -> (copies * B, ...), copy-major."""
    return x.repeat(copies, *([1] * (x.dim() - 1)))


def _repeat_groups(x: Tensor, copies: int) -> Tensor:
    """(G, R, ...) -> (G, copies * R, ...), copy-major within each group.

    The C-Net's recurrent state and cached task embedding are (G, R, ...) with the episode
    outermost within each group (:meth:`CNet.to_groups`: R = B * n shared, R = B per agent),
    so this is the layout of a batch made by :func:`_repeat_batch`.
    """
    return x.repeat(1, copies, *([1] * (x.dim() - 2)))


def intervention_generator(seed: int) -> torch.Generator:
    """The generator of an intervention's permutations and coin flips.

    Derived from ``seed`` (numpy ``SeedSequence``), not seeded with ``seed`` itself: the
    episodes are drawn from ``manual_seed(seed)``, and replaying that stream would make
    "random" messages copies of the episodes' own random state (in parity, of the bits).
    """
    from protocolscope.model.device import generator

    state = np.random.SeedSequence([seed, _INTERVENTION_STREAM]).generate_state(
        2, dtype=np.uint32)
    return generator(int(state[0]) << 31 | int(state[1]) >> 1)


@dataclass(frozen=True)
class Intervention:
    """A change to what the receiving agents hear while episodes are played.

    Only agents that receive a message at a step (those that hear some sender,
    ``Game.heard``) are touched, at ``steps`` (None: every step) and among ``agents``
    (None: all); everyone else keeps what they got.

    Attributes
    ----------
    mode : str
        ``"zero"``: all zeros (on a binary channel, the message 0, not silence);
        ``"replace"``: ``value`` (bits, broadcast to (B, n, bits));
        ``"permute"``: what the same agent heard at the same step in another episode (a
        random permutation of the episodes in which it receives);
        ``"flip"``: every bit inverted; ``"random"``: uniform random bits.
    value : sequence of float, optional
        The bits ``"replace"`` puts in.
    steps, agents : sequence of int, optional
        Where it applies.
    seed : int
        Seed of the permutations and coin flips (:func:`intervention_generator`).
    """

    mode: str
    value: Sequence[float] | None = None
    steps: Sequence[int] | None = None
    agents: Sequence[int] | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        require(self.mode in INTERVENTIONS, f"intervention must be one of "
                f"{', '.join(map(repr, INTERVENTIONS))}, got {self.mode!r}")
        require((self.mode == "replace") == (self.value is not None),
                "an intervention takes a value exactly when its mode is 'replace'")

    def hook(self, receivers: Callable[[], Tensor]) -> Callable[[int, Tensor], Tensor]:
        """``hook(t, incoming) -> incoming`` for the rollout's ``channel_hook``;
        ``receivers()`` gives the (B, n) bool of who receives at the current step."""
        gen = intervention_generator(self.seed)
        steps = None if self.steps is None else set(self.steps)

        def hook(t: int, incoming: Tensor) -> Tensor:
            if steps is not None and t not in steps:
                return incoming
            if self.mode == "zero" and self.agents is None:
                return torch.zeros_like(incoming)
            who = receivers()
            if self.agents is not None:
                chosen = torch.zeros_like(who)
                chosen[:, list(self.agents)] = True
                who = who & chosen
            if self.mode == "permute":
                return _permute_within(incoming, who, gen)
            if self.mode == "random":
                new = torch.randint(0, 2, incoming.shape, generator=gen).to(incoming.dtype)
            elif self.mode == "flip":
                new = 1 - incoming
            elif self.mode == "zero":
                new = torch.zeros_like(incoming)
            else:
                new = torch.as_tensor(self.value, dtype=incoming.dtype).expand_as(incoming)
            return torch.where(who.unsqueeze(-1), new, incoming)

        return hook


def _permute_within(incoming: Tensor, receivers: Tensor, gen: torch.Generator) -> Tensor:
    """Give each receiver the message another episode's same agent received this step:
    for each agent, a uniformly random permutation of the episodes in which it receives.
    Non-receivers keep what they got."""
    b, n, bits = incoming.shape
    keys = torch.where(receivers, torch.rand((b, n), generator=gen), 2.0)
    sources = keys.argsort(dim=0)  # receivers first, in random order
    slots = (~receivers).to(torch.uint8).argsort(dim=0, stable=True)  # receivers first, in order
    source_of = torch.empty_like(slots).scatter_(0, slots, sources)
    shuffled = incoming.gather(0, source_of.unsqueeze(-1).expand(b, n, bits))
    return torch.where(receivers.unsqueeze(-1), shuffled, incoming)


#: what the analyses that play take: a :class:`Policy` or a loaded checkpoint
PolicySource: TypeAlias = "Policy | Checkpoint"
