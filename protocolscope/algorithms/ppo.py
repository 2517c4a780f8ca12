"""Recurrent PPO over a channel: an actor-critic action learner that DIAL's channel plugs
into (docs/learners.md, "PPO").

Each agent's C-Net outputs logits for its environment actions, its message head and one
value ``V`` (a local critic: each agent's own history).  With ``critic="central"``
(MAPPO, Yu et al. 2022) it outputs :data:`CRITIC_FEATURES` features instead, and one MLP
per run over all agents' features gives the value of the episode's step, every agent's
(:meth:`protocolscope.model.cnet.CNet.central_value`): the critic sees every agent's
history in training, and execution, which uses no value, stays decentralised.  Three
channels make three methods:

=============  ==============================================================
``ppo``        DIAL's DRU: the receivers' policy and value losses reach the
               senders through the channel, as DIAL's TD error does
``ppo-words``  a word sampled from a softmax over ``2**bits`` words, an action
               like the environment action (IPPO with communication actions)
``ppo-nocomm`` nothing sent
=============  ==============================================================

One epoch: play ``B`` episodes per run with sampled actions (and words), no gradient;
per agent, generalised advantage estimation (Schulman et al. 2016) on the team reward
and the agent's value, with ``terminal`` ending the bootstrap::

    delta_t = c r_t + gamma (1 - terminal_t) V_{t+1} - V_t
    A_t     = delta_t + gamma lambda (1 - terminal_t) A_{t+1},     R_t = A_t + V_t

then ``ppo_epochs`` passes over ``ppo_minibatches`` minibatches of whole episodes (each
run's own episodes, a fresh split per pass).  A minibatch is replayed through the current
network with the recorded observations, actions and words (and, for ``ppo``, the recorded
DRU noise, so the messages are the current senders' functions of their parameters) and
one optimiser step is taken on (Schulman et al. 2017; with ``advantage_norm``, the
default, the advantages standardised over each run's minibatch)::

    rho_t = exp(log pi(u_t, m_t) - log pi_old(u_t, m_t))
    L = mean alive * [ -min(rho_t A_t, clip(rho_t, 1 - eps, 1 + eps) A_t)
                       + value_coef (V_t - R_t)^2 - entropy_coef H(pi_t) ]

``ppo-words`` scores the pair (action, word) as one action: its log-probability is the
sum, its entropy the sum of the two entropies.  The mean is over each run's alive agent
steps.  At execution the agents take the most likely action (and word); ``ppo``'s DRU
thresholds, as DIAL's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from torch import Tensor

from protocolscope.algorithms.base import Algorithm, Channel, Learner, Sent
from protocolscope.algorithms.dial import DRUChannel
from protocolscope.algorithms.nocomm import SilentChannel
from protocolscope.algorithms.pg import (
    PolicyWordChannel,
    entropy,
    log_policy,
    sample_categorical,
    standardised,
)
from protocolscope.algorithms.rollout import Step, StepObserver, Trace, rollout
from protocolscope.games.base import GameBatch
from protocolscope.model.dru import DRU
from protocolscope.streams import Generators, per_member, rand

# ------------------------------------------------------------------------ channels


@dataclass(frozen=True)
class PPODRUChannel(DRUChannel):
    """DIAL's DRU under PPO's action learner."""

    name: ClassVar[str] = "ppo"


@dataclass(frozen=True)
class PPOWordChannel(PolicyWordChannel):
    """A sampled word, scored with the action (IPPO with communication actions)."""

    name: ClassVar[str] = "ppo-words"


@dataclass(frozen=True)
class PPOSilentChannel(SilentChannel):
    """Nothing sent."""

    name: ClassVar[str] = "ppo-nocomm"


#: each agent's features for the centralised critic (``critic="central"``)
CRITIC_FEATURES = 32

# ------------------------------------------------------------------- the estimates


def gae(rewards: Tensor, values: Tensor, terminal: Tensor, alive: Tensor, gamma: float,
        lam: float) -> tuple[Tensor, Tensor]:
    """(T, B, n) advantages and returns of each agent: GAE(lambda) on the team reward
    ``rewards`` (T, B) and the agent's values (T, B, n) (module docstring).  Steps after
    the end (``alive`` False) are zero; an episode that runs to the horizon bootstraps on
    nothing after it."""
    steps = rewards.shape[0]
    live = alive.unsqueeze(-1).to(values.dtype)
    cont = (~terminal).unsqueeze(-1).to(values.dtype)
    advantages = torch.zeros_like(values)
    running = torch.zeros_like(values[0])
    next_value = torch.zeros_like(values[0])
    for t in range(steps - 1, -1, -1):  # T steps, not episodes
        delta = rewards[t].unsqueeze(-1) + gamma * cont[t] * next_value - values[t]
        running = (delta + gamma * lam * cont[t] * running) * live[t]
        advantages[t] = running
        next_value = values[t] * live[t]
    return advantages, (advantages + values) * live


def clipped_objective(ratio: Tensor, advantage: Tensor, clip: float) -> Tensor:
    """PPO's per-sample surrogate, ``min(rho A, clip(rho, 1 - eps, 1 + eps) A)``."""
    return torch.minimum(ratio * advantage, ratio.clamp(1 - clip, 1 + clip) * advantage)


# --------------------------------------------------------------------- the episodes


class _NoisyChannel:
    """A collection's channel: sends as ``channel`` does and keeps the DRU's noise (a
    channel whose gradient crosses), so that a replay sends the same noisy messages."""

    def __init__(self, channel: Channel) -> None:
        self.channel = channel
        self.noise: list[Tensor] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.channel, name)

    def send(self, m: Tensor, *, dru: DRU, epsilon: float, noisy_channel: bool,
             generator: Generators) -> Sent:
        if not self.channel.gradient_crosses:
            return self.channel.send(m, dru=dru, epsilon=epsilon, noisy_channel=noisy_channel,
                                     generator=generator)
        noise = dru.draw_noise(m, generator) if dru.sigma > 0 else torch.zeros_like(m)
        self.noise.append(noise)
        raw = m.detach()
        return Sent(channel=dru.noisy(m, noise), discrete=(raw > dru.threshold).float(),
                    raw=raw)


@dataclass
class Collected:
    """What a collection recorded, per step (lists over T of (rows, n, ...) tensors)."""

    obs: list[Tensor] = field(default_factory=list)
    incoming: list[Tensor] = field(default_factory=list)
    prev_action: list[Tensor] = field(default_factory=list)
    prev_message: list[Tensor | None] = field(default_factory=list)
    masks: list[Tensor] = field(default_factory=list)
    states: list[tuple[dict[str, Tensor], Tensor]] = field(default_factory=list)
    actions: list[Tensor] = field(default_factory=list)
    words: list[Tensor | None] = field(default_factory=list)
    log_prob: list[Tensor] = field(default_factory=list)
    values: list[Tensor] = field(default_factory=list)
    noise: list[Tensor] = field(default_factory=list)


class Collect(StepObserver):
    """Records every step's inputs and choices for the replays (``states``: the game's
    state when the step's messages were received, where messages must be received again);
    ``value_of(extra_out)`` gives the (rows, n) values of a step's extra outputs."""

    def __init__(self, record_states: bool, value_of: Any = None) -> None:
        self.record_states = record_states
        self.value_of = value_of or local_value
        self.episodes = Collected()

    def before_act(self, step: Step) -> None:
        ep = self.episodes
        ep.obs.append(step.obs)
        ep.incoming.append(step.incoming.detach())
        ep.prev_action.append(step.prev_action)
        ep.prev_message.append(step.prev_message)
        ep.masks.append(step.mask)
        if self.record_states:
            ep.states.append(({k: v.clone() for k, v in step.batch.state.items()},
                              step.batch.done.clone()))

    def after_step(self, step: Step) -> None:
        ep = self.episodes
        word = step.sent.message_input
        ep.actions.append(step.actions)
        ep.words.append(word)
        ep.values.append(self.value_of(step.extra_out))
        ep.log_prob.append(_log_prob(step.scores, step.mask, step.actions,
                                     step.message_out if word is not None else None, word)[0])


def local_value(extra: Tensor) -> Tensor:
    """Each agent's own value: its one extra output (a local critic)."""
    return extra[..., 0]


def _log_prob(scores: Tensor, mask: Tensor, actions: Tensor, word_scores: Tensor | None,
              words: Tensor | None) -> tuple[Tensor, Tensor]:
    """(rows, n) log pi(u) [+ log pi(m)] of what was taken, and the policies' entropy."""
    logp_u = log_policy(scores, mask)
    log_prob = logp_u.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
    ent = entropy(logp_u)
    if words is not None:
        logp_m = log_policy(word_scores, None)
        log_prob = log_prob + logp_m.gather(-1, words.unsqueeze(-1)).squeeze(-1)
        ent = ent + entropy(logp_m)
    return log_prob, ent


def _rows_of(batch: GameBatch, state: dict[str, Tensor], done: Tensor, rows: Tensor
             ) -> GameBatch:
    """The episodes ``rows`` of a recorded state, as a batch of their own."""
    return GameBatch(size=int(rows.numel()), generator=batch.generator, done=done[rows],
                     state={k: v[rows] if v.dim() else v for k, v in state.items()},
                     split=batch.split)


# ----------------------------------------------------------------------- the rule


class PPO(Algorithm):
    """Recurrent PPO with DIAL's channel (module docstring)."""

    name: ClassVar[str] = "ppo"
    channel_class: ClassVar[type[Channel]] = PPODRUChannel
    extra_outputs: ClassVar[int] = 1  # V
    #: the learner hands the epoch to :meth:`update` (several optimiser steps)
    own_updates: ClassVar[bool] = True

    @classmethod
    def extra_outputs_of(cls, config: Any) -> int:
        """One value per agent, or with ``critic="central"`` each agent's
        :data:`CRITIC_FEATURES` features for the centralised critic."""
        return CRITIC_FEATURES if config.critic == "central" else cls.extra_outputs

    def value_of(self, net: Any) -> Any:
        """(rows, n, extra) -> (rows, n) values: local, or the central critic's one value
        of each episode's step for every agent (``net.central_value``)."""
        if self.config.critic != "central":
            return local_value
        n = net.spec.n_agents
        return lambda extra: net.central_value(extra).unsqueeze(-1).expand(-1, n)

    def update(self, learner: Learner, generators: Generators) -> tuple[Tensor, Trace]:
        """One epoch: collect, then ``ppo_epochs`` x ``ppo_minibatches`` steps through
        ``learner.step``; returns (S,) the mean minibatch loss of each run and the
        collection's trace."""
        cfg = self.config
        game, size = learner.game, learner.size
        channel = _NoisyChannel(self.channel(game.message_bits, cfg))
        collect = Collect(record_states=channel.gradient_crosses,
                          value_of=self.value_of(learner.net))

        def act(scores: Tensor, mask: Tensor) -> Tensor:  # the policy's own sampling
            return sample_categorical(log_policy(scores, mask).exp(), generators)

        # 1. The collection: B episodes per run, sampled actions and words, the DRU's
        #    noise kept; no gradient.
        with torch.no_grad():
            trace = rollout(learner.net, game, cfg.batch_size, generators, channel=channel,
                            dru=learner.dru, act=act, noisy_channel=True, observers=[collect])
        ep = collect.episodes
        ep.noise = channel.noise
        # 2. GAE(lambda) per agent on the team reward (module docstring)
        rewards = trace.rewards * cfg.reward_scale if cfg.reward_scale != 1 else trace.rewards
        advantages, returns = gae(rewards, torch.stack(ep.values), trace.terminal, trace.alive,
                                  cfg.gamma, cfg.gae_lambda)
        old_log_prob = torch.stack(ep.log_prob)
        # 3. ppo_epochs passes over minibatches of each run's own episodes
        per, mb = cfg.batch_size, self.minibatch_size()
        totals = torch.zeros(size)
        steps = 0
        loss_of = learner.compiled_function(self.minibatch_loss)
        for _ in range(cfg.ppo_epochs):
            order = per_member(generators, torch.zeros(size * per, 1),
                               lambda g, x: rand((x.shape[0],), g).argsort().unsqueeze(-1))
            order = (order.view(size, per) + torch.arange(size).unsqueeze(-1) * per)
            for j in range(0, per, mb):
                rows = order[:, j:j + mb].reshape(-1)
                losses = loss_of(learner, trace, ep, rows, advantages[:, rows],
                                 returns[:, rows], old_log_prob[:, rows])
                learner.step(losses)
                totals += losses.detach()
                steps += 1
        return totals / steps, trace

    def minibatch_size(self) -> int:
        """Episodes per run in one minibatch (``batch_size / ppo_minibatches``, rounded up)."""
        return -(-self.config.batch_size // self.config.ppo_minibatches)

    def replay(self, learner: Learner, trace: Trace, ep: Collected, rows: Tensor
               ) -> tuple[Tensor, Tensor, Tensor]:
        """The current network on the recorded episodes ``rows``: (T, R, n) log-probs of
        what was taken, entropies and values.  With a channel whose gradient crosses, each
        step's messages are the current senders', through the recorded noise, received
        again from the recorded game state."""
        net, game, dru = learner.net, learner.game, learner.dru
        crosses = self.channel_class.gradient_crosses
        run = net.stepper() if hasattr(net, "stepper") else net
        embed_once = game.static_observation and game.obs_kind == "image"
        h = task = sent = None
        value_of, extra = self.value_of(net), self.extra_outputs_of(self.config)
        log_probs, entropies, values = [], [], []
        for t in range(len(ep.obs)):
            obs = ep.obs[t][rows]
            if crosses:
                state, done = ep.states[t]
                incoming = game.receive(_rows_of(trace.batch, state, done, rows), t, sent)
            else:
                incoming = ep.incoming[t][rows]
            if embed_once and t == 0:
                task = run.task_gates(obs)
            prev_message = None if ep.prev_message[t] is None else ep.prev_message[t][rows]
            q, m, h = run(obs, incoming, ep.prev_action[t][rows], h, prev_message, task, step=t)
            m, value = m[..., :-extra], value_of(m[..., -extra:])
            if crosses:  # the receivers' losses reach the senders through the DRU
                sent = dru.noisy(m, ep.noise[t][rows])
            word = ep.words[t]
            log_prob, ent = _log_prob(q, ep.masks[t][rows], ep.actions[t][rows],
                                      m if word is not None else None,
                                      None if word is None else word[rows])
            log_probs.append(log_prob)
            entropies.append(ent)
            values.append(value)
        return torch.stack(log_probs), torch.stack(entropies), torch.stack(values)

    def minibatch_loss(self, learner: Learner, trace: Trace, ep: Collected, rows: Tensor,
                       advantages: Tensor, returns: Tensor, old_log_prob: Tensor) -> Tensor:
        """(S,) each run's PPO loss on its episodes of ``rows`` (module docstring)."""
        cfg, size = self.config, learner.size
        log_prob, ent, value = self.replay(learner, trace, ep, rows)
        t, r, n = log_prob.shape
        live = trace.alive[:, rows].unsqueeze(-1).expand(t, r, n)
        live = live.reshape(t, size, r // size, n).permute(1, 0, 2, 3).reshape(size, -1)

        def per_run(x: Tensor) -> Tensor:  # (T, R, n) -> (S, T * R/S * n)
            return x.reshape(t, size, r // size, n).permute(1, 0, 2, 3).reshape(size, -1)

        weight = live.to(log_prob.dtype)
        count = weight.sum(-1).clamp(min=1)
        if cfg.advantage_norm:
            advantages = standardised(advantages, trace.alive[:, rows], size)
        adv = per_run(advantages)
        ratio = (per_run(log_prob) - per_run(old_log_prob)).exp()
        policy = -clipped_objective(ratio, adv, cfg.ppo_clip)
        value_loss = (per_run(value) - per_run(returns)).pow(2)
        per_sample = policy + cfg.value_coef * value_loss - cfg.entropy_coef * per_run(ent)
        return (per_sample * weight).sum(-1) / count


class PPOWords(PPO):
    """Recurrent PPO, the word sampled as part of the action (module docstring)."""

    name: ClassVar[str] = "ppo-words"
    channel_class: ClassVar[type[Channel]] = PPOWordChannel


class PPONoComm(PPO):
    """Recurrent PPO with nothing sent."""

    name: ClassVar[str] = "ppo-nocomm"
    channel_class: ClassVar[type[Channel]] = PPOSilentChannel
