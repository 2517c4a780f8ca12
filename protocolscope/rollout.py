"""Play a batch of episodes with a C-Net: the one rollout behind training,
evaluation and episode sampling.

All agents of all ``B`` episodes go through the network in one call per step.
What is sent on the channel depends on the method
(:mod:`protocolscope.methods`): DIAL's goes through the DRU, noisy when
``noisy_channel`` (training); RIAL's is an epsilon-greedy message index sent as bits;
NoComm sends zeros.

Episodes that have ended are masked (``alive``), not removed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

from protocolscope.cnet import CNet
from protocolscope.dru import DRU
from protocolscope.errors import require
from protocolscope.games.base import Game, GameBatch, concat_batches
from protocolscope.methods import epsilon_greedy, get_method
from protocolscope.streams import Generators, members


@dataclass
class Trace:
    """Per-step tensors of one rollout, stacked over time (T first)."""

    batch: GameBatch
    rewards: Tensor  # (T, B)
    alive: Tensor  # (T, B) bool: the step happened
    terminal: Tensor  # (T, B) bool: the episode ended at this step
    q_taken: Tensor  # (T, B, n) online Q of the action taken
    target_max: Tensor | None = None  # (T, B, n) max over legal actions of the target's Q
    qm_taken: Tensor | None = None  # RIAL: online Q of the message sent
    qm_target_max: Tensor | None = None  # RIAL: max over messages of the target's Q_m
    records: dict[str, Tensor] = field(default_factory=dict)  # see ``record=True``

    @property
    def episode_reward(self) -> Tensor:
        """(B,) total reward of each episode."""
        return self.rewards.sum(dim=0)


def rollout(
    net: CNet,
    game: Game,
    batch_size: int,
    generator: Generators,
    *,
    method: str,
    dru: DRU,
    epsilon: float,
    noisy_channel: bool,
    target: CNet | None = None,
    target_messages: str = "online",
    split: str = "train",
    record: bool = False,
    channel_hook: Callable[[int, Tensor], Tensor] | None = None,
) -> Trace:
    """Play ``batch_size`` episodes; with ``target`` also run the target network alongside.

    ``target_messages`` says what the target network receives: the messages the
    online network sent (``"online"``), or, for DIAL, the messages that the target's
    own senders put through their own DRU (``"own"``, the original code; for RIAL and
    NoComm the two are the same: the bits that were sent).

    ``channel_hook(t, incoming) -> incoming`` may replace the (B, n, bits) messages
    the agents receive at step ``t`` (interventions such as message ablations).

    With a sequence of S generators (a population, :mod:`protocolscope.streams`) each
    member plays ``batch_size`` episodes from its own generator: the batch has
    ``S * batch_size`` rows, member-major, and ``net`` is a population network.
    """
    if isinstance(generator, torch.Generator):
        batch = game.reset(batch_size, generator, split=split)
    else:
        batch = concat_batches([game.reset(batch_size, g, split=split) for g in generator])
    b, n, n_act = batch.size, game.n_agents, game.n_actions
    channel = get_method(method, game.message_bits)
    population = getattr(getattr(net, "spec", None), "population", 1)  # a scripted net: 1
    require(members(generator) == population,
            f"{members(generator)} random streams for a population of {population}")
    h = h_target = None  # the zero state: the first step skips the recurrent matmuls
    prev_action = torch.full((b, n), n_act, dtype=torch.long)
    prev_message = channel.initial_message_input(b, n)
    sent: Tensor | None = None
    sent_target: Tensor | None = None  # DIAL with target_messages="own"
    own_target = target_messages == "own" and channel.differentiable
    task = task_target = None  # image embeddings, computed once per episode
    embed_once = game.static_observation and game.obs_kind == "image"
    run = net.stepper() if hasattr(net, "stepper") else net  # weights prepared once
    run_target = None if target is None else (
        target.stepper() if hasattr(target, "stepper") else target)
    cols: dict[str, list[Tensor]] = {
        k: [] for k in ("rewards", "alive", "terminal", "q", "target_q", "masks", "qm_taken",
                        "qm_target_max", "actions", "messages", "messages_raw", "q_values",
                        "received", "heard", "observations")
    }
    for t in range(game.n_steps):
        alive = ~batch.done
        obs = game.observe(batch, t)
        incoming = game.receive(batch, t, sent)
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
        if run_target is not None:
            with torch.no_grad():
                if embed_once and t == 0:
                    task_target = run_target.task_gates(obs)
                incoming_t = (game.receive(batch, t, sent_target) if own_target
                              else incoming.detach())
                q_t, m_t, h_target = run_target(obs, incoming_t, prev_action, h_target,
                                                prev_message, task_target, step=t)
                if own_target:
                    sent_target = channel.send(m_t, dru=dru, epsilon=epsilon,
                                               noisy_channel=noisy_channel,
                                               generator=generator).channel
                cols["target_q"].append(q_t)
                cols["masks"].append(mask)
                qm_max = channel.message_target_max(m_t)
                if qm_max is not None:
                    cols["qm_target_max"].append(qm_max)
        actions = epsilon_greedy(q.detach(), mask, epsilon, generator)
        out = channel.send(m_out, dru=dru, epsilon=epsilon, noisy_channel=noisy_channel,
                           generator=generator)
        sent, discrete, raw, prev_message = out.channel, out.discrete, out.raw, out.message_input
        if out.q_taken is not None:
            cols["qm_taken"].append(out.q_taken)
        reward, terminal = game.step(batch, t, actions, discrete)
        cols["rewards"].append(reward)
        cols["alive"].append(alive)
        cols["terminal"].append(terminal)
        cols["q"].append(q)
        cols["actions"].append(actions)
        if record:
            cols["messages"].append(discrete)
            cols["messages_raw"].append(raw)
            cols["q_values"].append(q.detach())
            cols["received"].append(incoming.detach())
        prev_action = actions

    def stacked(name: str) -> Tensor | None:
        return torch.stack(cols[name]) if cols[name] else None

    # once over all steps, not once per step: 2 kernels (and graph nodes) instead of 2T
    actions_taken = stacked("actions")
    q_taken = stacked("q").gather(-1, actions_taken.unsqueeze(-1)).squeeze(-1)
    target_max = None
    if cols["target_q"]:
        target_max = stacked("target_q").masked_fill_(~stacked("masks"), float("-inf")).amax(-1)

    trace = Trace(
        batch=batch,
        rewards=stacked("rewards"),
        alive=stacked("alive"),
        terminal=stacked("terminal"),
        q_taken=q_taken,
        target_max=target_max,
        qm_taken=stacked("qm_taken"),
        qm_target_max=stacked("qm_target_max"),
    )
    if record:
        names = ("actions", "messages", "messages_raw", "q_values", "received", "heard",
                 "observations")
        trace.records = {k: actions_taken if k == "actions" else stacked(k)
                         for k in names if cols[k]}
    return trace
