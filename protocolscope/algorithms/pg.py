"""Actor-critic policy gradient: REINFORCE with a learned value baseline (Williams
1992; for emergent communication, Lazaridou, Peysakhovich and Baroni 2017).

Each agent's C-Net outputs logits for its environment actions, logits for its
``2**message_bits`` words and one value ``V``.  Actions and words are sampled from
the softmax policies (illegal actions have probability 0); the word is sent as its
binary digits.  No gradient crosses the channel: each agent learns from the team's
return alone.  Per agent and step, with ``G_t = c r_t + gamma G_{t+1}`` (``c =
reward_scale``, 1 by default) and the
advantage ``A_t = G_t - V_t`` (no gradient through ``A``; with ``advantage_norm``, the
default, standardised over each run's batch)::

    L = sum alive * [ -A_t (log pi(u_t) + log pi(m_t))          (policy gradient)
                      + value_coef (G_t - V_t)^2                 (the baseline)
                      - entropy_coef (H(pi_u) + H(pi_m)) ] / (B * n)

At execution the agents take the most likely action and word.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import Tensor

from protocolscope.algorithms.base import Algorithm, Channel, Learner, Sent, per_member_sum
from protocolscope.algorithms.rollout import Step, StepObserver, Trace, rollout
from protocolscope.model.dru import DRU
from protocolscope.streams import Generators, per_member, rand

#: what illegal actions' logits become: exp() underflows to exactly 0, and unlike
#: -inf it keeps 0 * log(0) and its gradient finite
MASKED = -1e9


def sample_categorical(probs: Tensor, generator: Generators) -> Tensor:
    """One index per row of ``probs`` (..., K), drawn by inverting the cumulative sum
    with one uniform number per row from each member's generator; an index of
    probability 0 is never drawn."""
    cdf = probs.cumsum(-1)
    u = per_member(generator, cdf[..., :1], lambda g, x: rand(x.shape, g))
    return (cdf <= u * cdf[..., -1:]).sum(-1).clamp_(max=probs.shape[-1] - 1)


def log_policy(logits: Tensor, mask: Tensor | None) -> Tensor:
    """log softmax of ``logits`` over the legal entries of ``mask``."""
    if mask is not None:
        logits = logits.masked_fill(~mask, MASKED)
    return torch.log_softmax(logits, dim=-1)


def entropy(logp: Tensor) -> Tensor:
    """The entropy of each row of a log-policy."""
    return -(logp.exp() * logp).sum(-1)


def standardised(advantage: Tensor, alive: Tensor, members: int) -> Tensor:
    """(T, R, n) advantages shifted and scaled to mean 0 and standard deviation 1 over
    each member's alive agent steps (its own rows: a member is its single run)."""
    t, rows, n = advantage.shape
    a = advantage.reshape(t, members, rows // members, n)
    w = alive.reshape(t, members, rows // members, 1).expand_as(a).to(a.dtype)
    dims = (0, 2, 3)
    count = w.sum(dims, keepdim=True).clamp(min=1)
    mean = (a * w).sum(dims, keepdim=True) / count
    var = ((a - mean).pow(2) * w).sum(dims, keepdim=True) / count
    return ((a - mean) / (var.sqrt() + 1e-8)).reshape(t, rows, n)


def returns(rewards: Tensor, gamma: float) -> Tensor:
    """(T, B) discounted returns ``G_t = r_t + gamma G_{t+1}`` (steps after the end
    have zero reward)."""
    out = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[0])
    for t in range(rewards.shape[0] - 1, -1, -1):  # T steps, not episodes
        running = rewards[t] + gamma * running
        out[t] = running
    return out


@dataclass(frozen=True)
class PolicyWordChannel(Channel):
    """A word sampled from a softmax policy over ``2**message_bits`` words in training
    (its most likely word at execution), sent as binary digits."""

    name: ClassVar[str] = "pg"
    per_word: ClassVar[bool] = True

    def send(self, m: Tensor, *, dru: DRU, epsilon: float, noisy_channel: bool,
             generator: Generators) -> Sent:
        if not noisy_channel:
            return self.greedy(m, dru.threshold)
        return self._word(sample_categorical(torch.softmax(m.detach(), -1), generator))

    def greedy(self, m: Tensor, threshold: float) -> Sent:
        return self._word(m.argmax(dim=-1))


class PolicySteps(StepObserver):
    """What the loss scores, per step: the legal actions (``masks``), the word scores
    (``message_scores``) and the word each agent sent (``words``), the value (``values``)."""

    def __init__(self) -> None:
        self.masks: list[Tensor] = []
        self.message_scores: list[Tensor] = []
        self.words: list[Tensor] = []
        self.values: list[Tensor] = []

    def after_step(self, step: Step) -> None:
        self.masks.append(step.mask)
        self.values.append(step.extra_out[..., 0])
        if step.sent.message_input is not None:
            self.message_scores.append(step.message_out)
            self.words.append(step.sent.message_input)

    def finish(self) -> dict[str, Tensor]:
        out = {"masks": torch.stack(self.masks), "values": torch.stack(self.values)}
        if self.words:
            out["message_scores"] = torch.stack(self.message_scores)
            out["words"] = torch.stack(self.words)
        return out


class PolicyGradient(Algorithm):
    """Actor-critic: sampled actions and words, REINFORCE with a value baseline."""

    name: ClassVar[str] = "pg"
    channel_class: ClassVar[type[Channel]] = PolicyWordChannel
    extra_outputs: ClassVar[int] = 1  # V

    def epoch_loss(self, learner: Learner, generators: Generators,
                   batch: Any = None) -> tuple[Tensor, Trace]:
        cfg = self.config
        channel = self.channel(learner.game.message_bits, cfg)

        def act(scores: Tensor, mask: Tensor) -> Tensor:  # the policy's own sampling explores
            return sample_categorical(log_policy(scores, mask).exp(), generators)

        # 1. The rollout: actions and words sampled from the softmax policies; nothing
        #    crosses the channel.  PolicySteps keeps what the loss scores.
        trace = rollout(learner.net, learner.game, cfg.batch_size, generators,
                        channel=channel, dru=learner.dru, act=act, noisy_channel=True,
                        observers=[PolicySteps()], batch=batch)
        # 2. The returns, the advantage against the value baseline, and 3. the loss
        #    (module docstring); the learner backpropagates it.
        return self.loss(trace, learner.size), trace

    def loss(self, trace: Trace, members: int) -> Tensor:
        """(S,) each member's actor-critic loss of a played batch (module docstring)."""
        cfg, extras = self.config, trace.extras
        alive = trace.alive.unsqueeze(-1).to(trace.scores.dtype)  # (T, B, 1)
        rewards = trace.rewards * cfg.reward_scale if cfg.reward_scale != 1 else trace.rewards
        g = returns(rewards, cfg.gamma).unsqueeze(-1)  # (T, B, 1): the team's return
        value = extras["values"]  # (T, B, n)
        logp_u = log_policy(trace.scores, extras["masks"])
        log_prob = logp_u.gather(-1, trace.actions.unsqueeze(-1)).squeeze(-1)
        ent = entropy(logp_u)
        if "words" in extras:  # the word each agent sent, scored by its policy
            logp_m = log_policy(extras["message_scores"], None)
            log_prob = log_prob + logp_m.gather(-1, extras["words"].unsqueeze(-1)).squeeze(-1)
            ent = ent + entropy(logp_m)
        advantage = (g - value).detach()
        if cfg.advantage_norm:  # 0.12 -> 0.38 on Lewis 8 x 3 bits (docs/learners.md, "pg")
            advantage = standardised(advantage, trace.alive, members)
        per_step = (-advantage * log_prob + cfg.value_coef * (g - value).pow(2)
                    - cfg.entropy_coef * ent) * alive
        t, rows, n = per_step.shape
        return per_member_sum(per_step, members) / (rows // members * n)
