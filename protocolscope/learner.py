"""The learning step shared by DIAL, RIAL and NoComm: one epoch = one batch of B
parallel episodes, a TD loss over all (step, episode, agent) at once, one update.

Loss (docs/learners.md)::

    y_t = r_t + gamma * (1 - terminal_t) * max_u' Q^-(t+1, u')      (legal u' only)
    L   = sum_{t, b, a} alive_t,b * (y_t - Q(t, u^a_t))^2 / (B * n)

DIAL trains only the environment Q-head this way; the message head learns from
the receivers' TD errors backpropagated through the DRU.  RIAL adds the same loss
for the message Q-head (its own bootstrap ``max_m' Q_m^-``), with no gradient
through the channel.  NoComm has no message head.
"""

from __future__ import annotations

import copy

import torch
from torch import Tensor

from protocolscope.config import TrainConfig
from protocolscope.games import Game
from protocolscope.network import build_network
from protocolscope.optim import Graves
from protocolscope.rollout import Trace, rollout


def td_errors_sq(q_taken: Tensor, target_max: Tensor, trace: Trace, gamma: float) -> Tensor:
    """(T, B, n) masked squared TD errors of one Q-head."""
    bootstrap = torch.zeros_like(target_max)
    bootstrap[:-1] = target_max[1:]
    not_terminal = (~trace.terminal).unsqueeze(-1)
    y = trace.rewards.unsqueeze(-1) + gamma * not_terminal * bootstrap
    err = (y - q_taken) * trace.alive.unsqueeze(-1)
    return err.pow(2)


def td_error_sq(q_taken: Tensor, target_max: Tensor, trace: Trace, gamma: float) -> Tensor:
    """Sum over (t, b, a) of the masked squared TD error, for one Q-head."""
    return td_errors_sq(q_taken, target_max, trace, gamma).sum()


def bootstrap_maxima(trace: Trace, avg_q: bool = False) -> tuple[Tensor, Tensor | None]:
    """The target maxima each head bootstraps on: (environment, message or None).

    ``avg_q`` (RIAL): both heads bootstrap on the mean of the two target maxima,
    ``(max_u' Q_u^- + max_m' Q_m^-) / 2``, as the original code's ``model_avg_q``.
    """
    env_max, msg_max = trace.target_max, trace.qm_target_max
    if avg_q and msg_max is not None:
        env_max = msg_max = (env_max + msg_max) / 2
    return env_max, msg_max


def td_loss(trace: Trace, gamma: float, avg_q: bool = False) -> Tensor:
    """The loss of one batch: environment head, plus the message head for RIAL
    (``avg_q``: :func:`bootstrap_maxima`)."""
    b, n = trace.q_taken.shape[1:]
    env_max, msg_max = bootstrap_maxima(trace, avg_q)
    loss = td_error_sq(trace.q_taken, env_max, trace, gamma)
    if trace.qm_taken is not None:
        loss = loss + td_error_sq(trace.qm_taken, msg_max, trace, gamma)
    return loss / (b * n)


def apply_update(config: TrainConfig, optimizer: torch.optim.Optimizer, loss: Tensor,
                 params: list[torch.nn.Parameter], clip_norm) -> None:
    """Backpropagate ``loss`` (times ``loss_scale``), clip, take one optimiser step.

    ``clip_norm(params, max_norm)`` clips the global gradient norm: one run's, or each
    population member's (:func:`protocolscope.population.clip_per_member`).
    """
    optimizer.zero_grad(set_to_none=True)
    (loss * config.loss_scale if config.loss_scale != 1 else loss).backward()
    if config.grad_clip > 0:
        clip_norm(params, config.grad_clip)
    if config.grad_clip_value > 0:  # the original: clamp(-10, 10) after dividing by n*B
        torch.nn.utils.clip_grad_value_(params, config.grad_clip_value, foreach=True)
    optimizer.step()


def make_optimizer(config: TrainConfig, params) -> torch.optim.Optimizer:
    """``config.optimizer`` over ``params``: torch's RMSprop, or Graves' (optim.py)."""
    if config.optimizer == "graves":
        return Graves(params, lr=config.lr, decay=config.graves_decay, eps=config.graves_eps)
    return torch.optim.RMSprop(params, lr=config.lr, alpha=config.rms_alpha,
                               eps=config.rms_eps, momentum=config.momentum, foreach=True)


def make_target(net: torch.nn.Module, target_bn: str) -> torch.nn.Module:
    """The target network theta^- of ``net`` (a copy, no gradients).

    ``target_bn="batch"``: it runs in training mode, as the online network, so it is a
    lagged copy of the same function.  ``"initial"`` (the original code, comm.lua):
    it stays in evaluation mode with every batch norm's running statistics at their
    initial values (mean 0, variance 1), so each batch norm is the fixed affine map
    ``gamma * x / sqrt(1 + eps) + beta``; :func:`sync_target` copies parameters only.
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


def sync_target(target: torch.nn.Module, net: torch.nn.Module, target_bn: str) -> None:
    """theta^- <- theta.  ``"batch"``: parameters and batch norm buffers (the whole
    state).  ``"initial"``: parameters only, as ``params_target:copy(params)`` of the
    flattened ``getParameters()`` vector in comm.lua, which holds no buffers."""
    if target_bn == "batch":
        target.load_state_dict(net.state_dict())
        return
    with torch.no_grad():
        for p_target, p in zip(target.parameters(), net.parameters(), strict=True):
            p_target.copy_(p)


class Learner:
    """Online and target C-Nets, the DRU and the optimiser of one run."""

    def __init__(self, config: TrainConfig, game: Game) -> None:
        self.config, self.game = config, game
        self.net = build_network(config, game)
        self.target = make_target(self.net, config.target_bn)
        self.dru = config.make_dru()
        self.optimizer = make_optimizer(config, self.net.parameters())

    def train_epoch(self, generator: torch.Generator) -> tuple[Tensor, Tensor]:
        """Play one batch with exploration and the noisy channel, take one step.

        Returns (loss, mean episode reward) as 0-d tensors: no host sync here.
        """
        cfg = self.config
        self.net.train()
        target_mode(self.target, cfg.target_bn)
        trace = rollout(
            self.net, self.game, cfg.batch_size, generator,
            method=cfg.method, dru=self.dru, epsilon=cfg.epsilon,
            noisy_channel=True, target=self.target, target_messages=cfg.target_messages,
        )
        loss = td_loss(trace, cfg.gamma, avg_q=cfg.rial_avg_q)
        apply_update(cfg, self.optimizer, loss, list(self.net.parameters()),
                     lambda ps, norm: torch.nn.utils.clip_grad_norm_(ps, norm, foreach=True))
        return loss.detach(), trace.episode_reward.mean()

    def sync_target(self) -> None:
        """theta^- <- theta (every ``target_update`` epochs; :func:`sync_target`)."""
        sync_target(self.target, self.net, self.config.target_bn)
