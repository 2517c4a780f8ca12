"""Play a batch of episodes with a C-Net: the one engine behind training, evaluation and
episode sampling.

All agents of all ``B`` episodes go through the network in one call per step.  The
engine knows no learning rule: it takes a channel (what is sent, and whether the
receivers' errors cross it), an ``act`` function (how actions are chosen while
learning; greedy without one) and step observers (:class:`StepObserver`: what an
algorithm keeps beside the rollout, a target network's bootstrap, RIAL's message
Q-values, the policy gradient's log-probabilities; what an analysis records).

Episodes that have ended are masked (``alive``), not removed.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from protocolscope.errors import require
from protocolscope.games.base import Game, GameBatch, concat_batches
from protocolscope.model.dru import DRU
from protocolscope.streams import Generators, members

#: ``act(scores, mask) -> actions``: the (B, n) actions of one step while learning, from
#: the (detached) (B, n, |U|) action scores and legal mask
Act = Callable[[Tensor, Tensor], Tensor]


def greedy_action(scores: Tensor, mask: Tensor | None) -> Tensor:
    """The legal action of highest score (Q-value or policy logit)."""
    if mask is not None:
        scores = scores.masked_fill(~mask, float("-inf"))
    return scores.argmax(dim=-1)


@dataclass
class Step:
    """What one step of a rollout has made, for the observers.

    Before the actions are chosen (:meth:`StepObserver.before_act`): the step ``t``, the
    episodes ``batch``, the (B, n, ...) observations ``obs``, what the agents hear
    (``incoming``), their previous actions and words, the legal ``mask``, the network's
    action ``scores``, its message head's output ``message_out`` and any outputs after it
    (``extra_out``: a value baseline), ``receive`` (what the receivers would get of a
    sent tensor, at this step), ``embed_once`` (the game's image is embedded once, at
    step 0) and ``send_kwargs`` (what :meth:`Channel.send` takes).  After the game stepped
    (:meth:`StepObserver.after_step`), also the ``actions``, what was ``sent`` (the
    channel's :class:`~protocolscope.algorithms.base.Sent`), the ``reward``, the episodes
    that ended (``terminal``) and those that were running (``alive``).
    """

    t: int
    batch: GameBatch
    obs: Tensor
    incoming: Tensor
    prev_action: Tensor
    prev_message: Tensor | None
    mask: Tensor
    scores: Tensor
    message_out: Tensor
    extra_out: Tensor | None
    receive: Callable[[Tensor | None], Tensor]
    embed_once: bool
    send_kwargs: dict[str, Any]
    actions: Tensor | None = None
    sent: Any = None
    reward: Tensor | None = None
    terminal: Tensor | None = None
    alive: Tensor | None = None


class StepObserver:
    """Something that runs beside a rollout: :meth:`before_act` and :meth:`after_step`
    see each step, :meth:`finish` returns what it kept, stacked over time, for
    :attr:`Trace.extras`."""

    def before_act(self, step: Step) -> None:
        """After the network's outputs of ``step.t``, before the actions are chosen (a
        target network steps here: it may draw from the channel's noise in this order)."""

    def after_step(self, step: Step) -> None:
        """After the game took ``step.t``'s actions and messages."""

    def finish(self) -> dict[str, Tensor]:
        """What this observer kept, by name (merged into :attr:`Trace.extras`)."""
        return {}


@dataclass
class Trace:
    """Per-step tensors of one rollout, stacked over time (T first)."""

    batch: GameBatch
    rewards: Tensor  # (T, B)
    alive: Tensor  # (T, B) bool: the step happened
    terminal: Tensor  # (T, B) bool: the episode ended at this step
    scores: Tensor  # (T, B, n, |U|) the network's action scores (Q-values or logits)
    actions: Tensor  # (T, B, n) the actions taken
    #: what the observers kept (``target_max``: a target network's bootstrap, ...)
    extras: dict[str, Tensor] = field(default_factory=dict)
    #: what an episode record holds (:class:`protocolscope.execution.play.Recorder`)
    records: dict[str, Tensor] = field(default_factory=dict)

    @property
    def q_taken(self) -> Tensor:
        """(T, B, n) the score (Q-value) of the action taken."""
        return self.scores.gather(-1, self.actions.unsqueeze(-1)).squeeze(-1)

    @property
    def episode_reward(self) -> Tensor:
        """(B,) total reward of each episode."""
        return self.rewards.sum(dim=0)


def reset_batch(game: Game, batch_size: int, generator: Generators,
                split: str = "train") -> GameBatch:
    """Start ``batch_size`` episodes per run (member-major for a population)."""
    if isinstance(generator, torch.Generator):
        return game.reset(batch_size, generator, split=split)
    return concat_batches([game.reset(batch_size, g, split=split) for g in generator])


def rollout(
    net: Any,
    game: Game,
    batch_size: int,
    generator: Generators,
    *,
    channel: Any,
    dru: DRU,
    act: Act | None = None,
    epsilon: float = 0.0,
    noisy_channel: bool = False,
    observers: Sequence[StepObserver] = (),
    split: str = "train",
    channel_hook: Callable[[int, Tensor], Tensor] | None = None,
    batch: GameBatch | None = None,
) -> Trace:
    """Play ``batch_size`` episodes of ``game`` with ``net`` (a C-Net: its stepper is
    prepared once; or any callable with the stepper's signature) over ``channel`` (a
    :class:`~protocolscope.algorithms.base.Channel`).

    ``act(scores, mask)`` chooses the actions while learning (epsilon-greedy, or sampled
    from a policy); without it, the legal action of highest score.  ``noisy_channel``
    sends through the training channel (DIAL's noisy DRU, a sampled word), ``epsilon`` is
    a word channel's exploration (RIAL); ``observers`` see every step (module docstring).

    ``batch`` plays episodes already started (:func:`reset_batch`, drawn from the same
    generators before the epoch: a compiled epoch, :mod:`protocolscope.training.compiled`).
    ``channel_hook(t, incoming) -> incoming`` may replace the (B, n, bits) messages the
    agents receive at step ``t`` (interventions such as message ablations).

    With a sequence of S generators (a population, :mod:`protocolscope.streams`) each
    member plays ``batch_size`` episodes from its own generator: the batch has
    ``S * batch_size`` rows, member-major, and ``net`` is a population network.
    """
    if batch is None:
        batch = reset_batch(game, batch_size, generator, split)
    b, n, n_act = batch.size, game.n_agents, game.n_actions
    spec = getattr(net, "spec", None)  # a scripted net has none: one member, no extras
    population = getattr(spec, "population", 1)
    require(members(generator) == population,
            f"{members(generator)} random streams for a population of {population}")
    extra_outputs = getattr(spec, "extra_outputs", 0)
    h = None  # the zero state: the first step skips the recurrent matmuls
    prev_action = torch.full((b, n), n_act, dtype=torch.long)
    prev_message = channel.initial_message_input(b, n)
    sent: Tensor | None = None
    task = None  # image embeddings, computed once per episode
    embed_once = game.static_observation and game.obs_kind == "image"
    run = net.stepper() if hasattr(net, "stepper") else net  # weights prepared once
    send_kwargs = dict(dru=dru, epsilon=epsilon, noisy_channel=noisy_channel,
                       generator=generator)
    rewards, alives, terminals, scores, actions_taken = [], [], [], [], []
    for t in range(game.n_steps):
        alive = ~batch.done
        obs = game.observe(batch, t)
        incoming = game.receive(batch, t, None if sent is None else channel.deliver(sent))
        if channel_hook is not None:
            incoming = channel_hook(t, incoming)
        mask = game.action_mask(batch, t)
        if embed_once and t == 0:
            task = run.task_gates(obs)
        q, m_out, h = run(obs, incoming, prev_action, h, prev_message, task, step=t)
        extra = None
        if extra_outputs:  # outputs after the message head (a value baseline)
            m_out, extra = m_out[..., :-extra_outputs], m_out[..., -extra_outputs:]
        step = Step(t=t, batch=batch, obs=obs, incoming=incoming, prev_action=prev_action,
                    prev_message=prev_message, mask=mask, scores=q, message_out=m_out,
                    extra_out=extra, receive=lambda s, t=t: game.receive(batch, t, s),
                    embed_once=embed_once, send_kwargs=send_kwargs)
        for observer in observers:
            observer.before_act(step)
        actions = act(q.detach(), mask) if act is not None else greedy_action(q.detach(), mask)
        out = channel.send(m_out, **send_kwargs)
        sent, prev_message = out.channel, out.message_input
        reward, terminal = game.step(batch, t, actions, out.discrete)
        step.actions, step.sent, step.reward, step.terminal, step.alive = (
            actions, out, reward, terminal, alive)
        for observer in observers:
            observer.after_step(step)
        rewards.append(reward)
        alives.append(alive)
        terminals.append(terminal)
        scores.append(q)
        actions_taken.append(actions)
        prev_action = actions
    # once over all steps, not once per step: 1 kernel (and graph node) instead of T
    trace = Trace(batch=batch, rewards=torch.stack(rewards), alive=torch.stack(alives),
                  terminal=torch.stack(terminals), scores=torch.stack(scores),
                  actions=torch.stack(actions_taken))
    for observer in observers:
        trace.extras.update(observer.finish())
    return trace
