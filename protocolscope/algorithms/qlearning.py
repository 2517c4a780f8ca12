"""Deep recurrent Q-learning with a target network: what DIAL, RIAL, NoComm and the
Gumbel-softmax channel share (section 5 of the paper; docs/learners.md, "Loss").

Read top to bottom: the TD target, the target network (made, stepped beside the
online network as a rollout observer, synced), then :class:`QLearning`, what the
Q-learning algorithms keep between epochs.  Each algorithm's file plays its epoch with
these helpers: DIAL (and NoComm, Gumbel) the environment head's TD loss, RIAL also the
message head's::

    y_t = c r_t + gamma * (1 - terminal_t) * max_u' Q^-(t+1, u')    (legal u' only)
    L   = sum_{t, b, a} alive_t,b * rho(y_t - Q(t, u^a_t)) / (B * n)

with ``c = reward_scale`` (1 in the paper) and ``rho(d) = d^2`` (the paper) or, with
``td_loss="huber"`` (the config field; ``rho`` below), ``d^2`` for ``|d| <= 1`` and
``2|d| - 1`` beyond: twice the Huber loss of DQN (Mnih et al. 2015), so it is the squared
error wherever that is below 1 (docs/learners.md, "Rewards of any size").
"""

from __future__ import annotations

import copy
from typing import Any, ClassVar

import torch
from torch import Tensor

from protocolscope.algorithms.base import Algorithm, per_member_sum
from protocolscope.algorithms.rollout import Step, StepObserver
from protocolscope.model.population import load_member_states, member_network

# ------------------------------------------------------------------- the TD target


#: the TD losses rho(d) of ``td_loss``
TD_LOSSES = ("squared", "huber")


def td_losses(q_taken: Tensor, target_max: Tensor, trace: Any, gamma: float,
              reward_scale: float = 1.0, rho: str = "squared") -> Tensor:
    """(T, B, n) masked TD losses rho(y - Q) of one Q-head: squared errors, or with
    ``rho="huber"`` twice the Huber loss (module docstring)."""
    bootstrap = torch.zeros_like(target_max)
    bootstrap[:-1] = target_max[1:]
    not_terminal = (~trace.terminal).unsqueeze(-1)
    rewards = trace.rewards if reward_scale == 1 else trace.rewards * reward_scale
    y = rewards.unsqueeze(-1) + gamma * not_terminal * bootstrap
    err = (y - q_taken) * trace.alive.unsqueeze(-1)
    if rho == "huber":
        size = err.abs()
        return torch.where(size <= 1, err.pow(2), 2 * size - 1)
    return err.pow(2)


def bootstrap_maxima(trace: Any, avg_q: bool = False) -> tuple[Tensor, Tensor | None]:
    """The target maxima each head bootstraps on: (environment, message or None).

    ``avg_q`` (RIAL): both heads bootstrap on the mean of the two target maxima,
    ``(max_u' Q_u^- + max_m' Q_m^-) / 2``, as the original code's ``model_avg_q``.
    """
    env_max, msg_max = trace.extras["target_max"], trace.extras.get("qm_target_max")
    if avg_q and msg_max is not None:
        env_max = msg_max = (env_max + msg_max) / 2
    return env_max, msg_max


def td_loss_per_member(trace: Any, gamma: float, members: int, avg_q: bool = False,
                       reward_scale: float = 1.0, rho: str = "squared") -> Tensor:
    """(S,) losses: each member's TD loss on its rows, environment head plus, for RIAL,
    the message head.  The two heads are summed apart, then added, so that one member
    rounds exactly as the single run always did."""
    q_taken = trace.q_taken
    t, rows, n = q_taken.shape
    env_max, msg_max = bootstrap_maxima(trace, avg_q)
    loss = per_member_sum(td_losses(q_taken, env_max, trace, gamma, reward_scale, rho),
                          members)
    if "qm_taken" in trace.extras:  # RIAL: the Q-value of the word sent (MessageQ)
        loss = loss + per_member_sum(td_losses(trace.extras["qm_taken"], msg_max, trace,
                                               gamma, reward_scale, rho), members)
    return loss / (rows // members * n)


def td_loss(trace: Any, gamma: float, avg_q: bool = False, reward_scale: float = 1.0,
            rho: str = "squared") -> Tensor:
    """The loss of one run's batch (0-d): :func:`td_loss_per_member` of one member."""
    return td_loss_per_member(trace, gamma, 1, avg_q, reward_scale, rho)[0]


# --------------------------------------------------------------- the target network


def make_target(net: torch.nn.Module, target_bn: str) -> torch.nn.Module:
    """The target network theta^- of ``net`` (a copy, no gradients).

    ``target_bn="batch"``: it runs in training mode, as the online network, so it is a
    lagged copy of the same function.  ``"initial"`` (the original code, comm.lua):
    it stays in evaluation mode with every batch norm's running statistics at their
    initial values (mean 0, variance 1), so each batch norm is the fixed affine map
    ``gamma * x / sqrt(1 + eps) + beta``; :func:`copy_to_target` copies parameters only.
    """
    target = copy.deepcopy(net)
    target.requires_grad_(False)
    if target_bn == "initial":
        for module in target.modules():
            if hasattr(module, "running_mean"):
                module.running_mean.zero_()
                module.running_var.fill_(1.0)
        target.set_bn_eval("running")  # eval mode on running statistics, whatever bn_eval
        target.eval()
    return target


def target_mode(target: torch.nn.Module, target_bn: str) -> None:
    """Put the target in the mode its ``target_bn`` plays an epoch in."""
    target.train(target_bn == "batch")


def copy_to_target(target: torch.nn.Module, net: torch.nn.Module, target_bn: str) -> None:
    """theta^- <- theta.  ``"batch"``: parameters and batch norm buffers (the whole
    state).  ``"initial"``: parameters only, as ``params_target:copy(params)`` of the
    flattened ``getParameters()`` vector in comm.lua, which holds no buffers."""
    if target_bn == "batch":
        target.load_state_dict(net.state_dict())
        return
    with torch.no_grad():
        for p_target, p in zip(target.parameters(), net.parameters(), strict=True):
            p_target.copy_(p)


class TargetStep(StepObserver):
    """The target network played beside the online network, step by step, without
    gradients: its Q-values give the bootstrap ``max_u' Q^-(t, u')`` (``target_max``) and,
    with ``message_q`` (RIAL), ``max_m' Q_m^-(t, m')`` (``qm_target_max``).

    ``own_messages`` (DIAL's ``target_messages="own"``, the original code): the target
    receives the messages that its own senders put through their own channel, instead
    of the online network's (detached) ones.
    """

    def __init__(self, target: torch.nn.Module, channel: Any, own_messages: bool,
                 message_q: bool) -> None:
        self.run = target.stepper() if hasattr(target, "stepper") else target
        self.channel, self.own = channel, own_messages and channel.gradient_crosses
        self.message_q = message_q
        self.h = self.task = self.sent = None
        self.q: list[Tensor] = []
        self.masks: list[Tensor] = []
        self.qm_max: list[Tensor] = []

    def before_act(self, step: Step) -> None:
        with torch.no_grad():
            if step.embed_once and step.t == 0:
                self.task = self.run.task_gates(step.obs)
            heard = step.receive(self.sent) if self.own else step.incoming.detach()
            q, m, self.h = self.run(step.obs, heard, step.prev_action, self.h,
                                    step.prev_message, self.task, step=step.t)
            if self.own:
                self.sent = self.channel.send(m, **step.send_kwargs).channel
            self.q.append(q)
            self.masks.append(step.mask)
            if self.message_q:  # RIAL: the message head's bootstrap, max_m' Q_m^-
                self.qm_max.append(m.amax(-1))

    def finish(self) -> dict[str, Tensor]:
        # once over all steps, not once per step: 2 kernels (and graph nodes) instead of 2T
        target_max = torch.stack(self.q).masked_fill_(~torch.stack(self.masks),
                                                      float("-inf")).amax(-1)
        out = {"target_max": target_max}
        if self.qm_max:
            out["qm_target_max"] = torch.stack(self.qm_max)
        return out


# ----------------------------------------------------------------- the algorithm


class QLearning(Algorithm):
    """What the Q-learning algorithms keep beside the online network: a target network,
    reset to it every ``target_update`` epochs (:meth:`before_epoch`).  Each subclass's
    :meth:`epoch_loss` plays the epoch with :meth:`target_step` beside it."""

    has_target: ClassVar[bool] = True

    def setup(self, net: torch.nn.Module) -> None:
        self.target = make_target(net, self.config.target_bn)

    def before_epoch(self, net: torch.nn.Module, epoch: int) -> None:
        if epoch > 0 and epoch % self.config.target_update == 0:
            self.sync_target(net)

    def sync_target(self, net: torch.nn.Module) -> None:
        """theta^- <- theta now (:func:`copy_to_target`)."""
        copy_to_target(self.target, net, self.config.target_bn)

    def target_step(self, channel: Any, message_q: bool = False) -> TargetStep:
        """The target network, in its epoch's mode, as an observer of this epoch's
        rollout over ``channel`` (:class:`TargetStep`)."""
        target_mode(self.target, self.config.target_bn)
        return TargetStep(self.target, channel, self.config.target_messages == "own",
                          message_q)

    def extra_state(self, k: int) -> dict[str, Any]:
        return {"target": member_network(self.target, k)}

    def load_extra_state(self, states: list[dict[str, Any]]) -> None:
        load_member_states(self.target, states, "target")
