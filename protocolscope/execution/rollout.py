"""Play a batch of episodes with a C-Net: the one rollout behind training,
evaluation and episode sampling.

All agents of all ``B`` episodes go through the network in one call per step.
What is sent on the channel, and how actions are chosen while learning, is the
algorithm's (:mod:`protocolscope.algorithms`): DIAL's messages go through the DRU, noisy
when ``noisy_channel`` (training); RIAL's are an epsilon-greedy message index sent as
bits; NoComm sends zeros; policy gradient samples words and actions.

Episodes that have ended are masked (``alive``), not removed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

from protocolscope.algorithms import Algorithm, algorithm_class, greedy_action
from protocolscope.algorithms.base import StepCompanion
from protocolscope.algorithms.qlearning import TargetStep
from protocolscope.errors import require
from protocolscope.games.base import Game, GameBatch, concat_batches
from protocolscope.model.cnet import CNet
from protocolscope.model.dru import DRU
from protocolscope.streams import Generators, members


@dataclass
class Trace:
    """Per-step tensors of one rollout, stacked over time (T first)."""

    batch: GameBatch
    rewards: Tensor  # (T, B)
    alive: Tensor  # (T, B) bool: the step happened
    terminal: Tensor  # (T, B) bool: the episode ended at this step
    q_taken: Tensor  # (T, B, n) online Q (action score) of the action taken
    scores: Tensor | None = None  # (T, B, n, |U|) online action scores (Q or logits)
    actions: Tensor | None = None  # (T, B, n) the actions taken
    target_max: Tensor | None = None  # (T, B, n) max over legal actions of the target's Q
    qm_taken: Tensor | None = None  # RIAL: online Q of the message sent
    qm_target_max: Tensor | None = None  # RIAL: max over messages of the target's Q_m
    # what an algorithm with ``needs_scores`` reads (policy gradient)
    masks: Tensor | None = None  # (T, B, n, |U|) legal actions
    message_scores: Tensor | None = None  # (T, B, n, M) the message head's outputs
    words: Tensor | None = None  # (T, B, n) the word each agent sent
    extra: Tensor | None = None  # (T, B, n, k) the outputs after the message head (V)
    records: dict[str, Tensor] = field(default_factory=dict)  # see ``record=True``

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
    net: CNet,
    game: Game,
    batch_size: int,
    generator: Generators,
    *,
    method: str | Algorithm,
    dru: DRU,
    epsilon: float,
    noisy_channel: bool,
    explore: bool | None = None,
    companion: StepCompanion | None = None,
    target: CNet | None = None,
    target_messages: str = "online",
    split: str = "train",
    record: bool = False,
    channel_hook: Callable[[int, Tensor], Tensor] | None = None,
    batch: GameBatch | None = None,
) -> Trace:
    """Play ``batch_size`` episodes with ``method``'s channel (a name, or the training
    :class:`~protocolscope.algorithms.Algorithm` with its options).

    ``explore`` (default: ``epsilon > 0``) chooses actions as the algorithm does while
    learning (epsilon-greedy, or sampled from a policy); otherwise the legal action of
    highest score.  ``noisy_channel`` sends through the training channel (DIAL's noisy
    DRU, a sampled word).  ``companion`` steps beside the network (the algorithm's
    target network, :meth:`Algorithm.companion`); ``target`` is the older way to ask
    for a Q-learning target network, ``target_messages`` saying what it receives: the
    messages the online network sent (``"online"``) or, for a channel whose gradient
    crosses, those its own senders put through their own channel (``"own"``).

    ``batch`` plays episodes already started (:func:`reset_batch`, drawn from the same
    generators before the epoch: a compiled epoch, :mod:`protocolscope.training.compiled`).

    ``channel_hook(t, incoming) -> incoming`` may replace the (B, n, bits) messages
    the agents receive at step ``t`` (interventions such as message ablations).

    With a sequence of S generators (a population, :mod:`protocolscope.streams`) each
    member plays ``batch_size`` episodes from its own generator: the batch has
    ``S * batch_size`` rows, member-major, and ``net`` is a population network.
    """
    if batch is None:
        batch = reset_batch(game, batch_size, generator, split)
    b, n, n_act = batch.size, game.n_agents, game.n_actions
    algo = method if isinstance(method, Algorithm) else algorithm_class(method)(None)
    channel = algo.channel(game.message_bits, algo.config)
    explore = epsilon > 0 if explore is None else explore
    population = getattr(getattr(net, "spec", None), "population", 1)  # a scripted net: 1
    require(members(generator) == population,
            f"{members(generator)} random streams for a population of {population}")
    if companion is None and target is not None:
        companion = TargetStep(target, channel, target_messages == "own",
                               getattr(algo, "message_q", False))
    extra_outputs = algo.extra_outputs
    h = None  # the zero state: the first step skips the recurrent matmuls
    prev_action = torch.full((b, n), n_act, dtype=torch.long)
    prev_message = channel.initial_message_input(b, n)
    sent: Tensor | None = None
    task = None  # image embeddings, computed once per episode
    embed_once = game.static_observation and game.obs_kind == "image"
    run = net.stepper() if hasattr(net, "stepper") else net  # weights prepared once
    send_kwargs = dict(dru=dru, epsilon=epsilon, noisy_channel=noisy_channel,
                       generator=generator)
    cols: dict[str, list[Tensor]] = {
        k: [] for k in ("rewards", "alive", "terminal", "q", "masks", "qm_taken", "actions",
                        "messages", "messages_raw", "q_values", "received", "heard",
                        "observations", "message_scores", "words", "extra")
    }
    for t in range(game.n_steps):
        alive = ~batch.done
        obs = game.observe(batch, t)
        incoming = game.receive(batch, t, None if sent is None else channel.deliver(sent))
        if channel_hook is not None:
            incoming = channel_hook(t, incoming)
        if record:  # before step: a game's state may move on in step
            cols["heard"].append(game.heard(batch, t))
            if game.obs_kind == "discrete":
                cols["observations"].append(obs)
        mask = game.action_mask(batch, t)
        if embed_once and t == 0:
            task = run.task_gates(obs)
        q, m_out, h = run(obs, incoming, prev_action, h, prev_message, task, step=t)
        if extra_outputs:  # outputs after the message head (a value baseline)
            cols["extra"].append(m_out[..., -extra_outputs:])
            m_out = m_out[..., :-extra_outputs]
        if companion is not None:
            companion.step(t, obs=obs, incoming=incoming, prev_action=prev_action,
                           prev_message=prev_message, mask=mask,
                           receive=lambda s, t=t: game.receive(batch, t, s),
                           embed_once=embed_once, send_kwargs=send_kwargs)
        actions = (algo.act(q.detach(), mask, epsilon, generator) if explore
                   else greedy_action(q.detach(), mask))
        out = channel.send(m_out, **send_kwargs)
        sent, discrete, raw, prev_message = out.channel, out.discrete, out.raw, out.message_input
        if out.q_taken is not None:
            cols["qm_taken"].append(out.q_taken)
        if algo.needs_scores:
            cols["masks"].append(mask)
            if channel.per_word and out.message_input is not None:
                cols["message_scores"].append(m_out)
                cols["words"].append(out.message_input)
        reward, terminal = game.step(batch, t, actions, discrete)
        cols["rewards"].append(reward)
        cols["alive"].append(alive)
        cols["terminal"].append(terminal)
        cols["q"].append(q)
        cols["actions"].append(actions)
        if record:
            said = game.said(batch, t, discrete)
            cols["messages"].append(said)
            # a game that spoke for the agents: its words are the messages, before and after
            cols["messages_raw"].append(raw if said is discrete else said)
            cols["q_values"].append(q.detach())
            cols["received"].append(incoming.detach())
        prev_action = actions

    def stacked(name: str) -> Tensor | None:
        return torch.stack(cols[name]) if cols[name] else None

    # once over all steps, not once per step: 2 kernels (and graph nodes) instead of 2T
    actions_taken = stacked("actions")
    scores = stacked("q")
    q_taken = scores.gather(-1, actions_taken.unsqueeze(-1)).squeeze(-1)
    beside = companion.finish() if companion is not None else {}

    trace = Trace(
        batch=batch,
        rewards=stacked("rewards"),
        alive=stacked("alive"),
        terminal=stacked("terminal"),
        q_taken=q_taken,
        scores=scores,
        actions=actions_taken,
        target_max=beside.get("target_max"),
        qm_taken=stacked("qm_taken"),
        qm_target_max=beside.get("qm_target_max"),
        masks=stacked("masks"),
        message_scores=stacked("message_scores"),
        words=stacked("words"),
        extra=stacked("extra"),
    )
    if record:
        names = ("actions", "messages", "messages_raw", "q_values", "received", "heard",
                 "observations")
        trace.records = {k: actions_taken if k == "actions" else stacked(k)
                         for k in names if cols[k]}
    return trace
