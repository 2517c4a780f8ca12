"""One learner for any number of runs: an epoch is one batch of B parallel episodes per
run, the algorithm's loss, one update.

A single run is a population of one (docs/population.md): the S runs of one config
(seeds differ) are stacked on the C-Net's group axis, so every layer and step is one
batched call for all of them, and each keeps its own weights, episodes, optimiser
state, gradient clipping and target network.  What is learned, and how, is the
algorithm's (:mod:`protocolscope.algorithms`); this file is the loop around it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from protocolscope.algorithms import algorithm_class
from protocolscope.config import TrainConfig
from protocolscope.errors import require
from protocolscope.games import Game
from protocolscope.games.base import GameBatch
from protocolscope.model.network import build_network
from protocolscope.model.population import (
    _StateDict,
    clip_per_member,
    load_member_states,
    member_network,
    member_optimizer_state,
    stack_networks,
    stack_optimizer_states,
)
from protocolscope.streams import Generators
from protocolscope.training.optim import Graves


def apply_update(config: TrainConfig, optimizer: torch.optim.Optimizer, loss: Tensor,
                 params: list[torch.nn.Parameter], clip_norm) -> None:
    """Backpropagate ``loss`` (times ``loss_scale``), clip, take one optimiser step.

    ``clip_norm(params, max_norm)`` clips the global gradient norm of each run
    (:func:`protocolscope.model.population.clip_per_member`).
    """
    optimizer.zero_grad(set_to_none=True)
    (loss * config.loss_scale if config.loss_scale != 1 else loss).backward()
    if config.grad_clip > 0:
        clip_norm(params, config.grad_clip)
    if config.grad_clip_value > 0:  # the original: clamp(-10, 10) after dividing by n*B
        torch.nn.utils.clip_grad_value_(params, config.grad_clip_value, foreach=True)
    optimizer.step()


def make_optimizer(config: TrainConfig, params) -> torch.optim.Optimizer:
    """``config.optimizer`` over ``params``: torch's RMSprop, Graves' (optim.py), or torch's
    Adam.  Each is element-wise, so the members of a population stay independent."""
    if config.optimizer == "graves":
        return Graves(params, lr=config.lr, decay=config.graves_decay, eps=config.graves_eps)
    if config.optimizer == "adam":
        return torch.optim.Adam(params, lr=config.lr, eps=config.adam_eps, foreach=True)
    return torch.optim.RMSprop(params, lr=config.lr, alpha=config.rms_alpha,
                               eps=config.rms_eps, momentum=config.momentum, foreach=True)


class Learner:
    """The online C-Net of S >= 1 runs, their algorithm, DRU and one optimiser.

    ``configs`` is one config (a single run) or one per run; they may differ only in
    ``seed``.  Member k starts from the weights that ``torch.manual_seed(seed_k)``
    draws, as the single run of that seed does.
    """

    def __init__(self, configs: TrainConfig | Sequence[TrainConfig], game: Game) -> None:
        configs = [configs] if isinstance(configs, TrainConfig) else list(configs)
        base = configs[0]
        for cfg in configs:
            require(dataclasses.replace(cfg, seed=base.seed) == base,
                    "population members may differ only in their seed")
        self.configs, self.game, self.config = configs, game, base
        self.size = len(configs)
        nets = []
        for cfg in configs:
            torch.manual_seed(cfg.seed)  # member k starts as the single run of seed k
            nets.append(build_network(cfg, game))
        self.net = stack_networks(nets)
        self.algorithm = algorithm_class(base.method)(base)
        self.algorithm.setup(self.net)
        self.dru = base.make_dru()
        self.optimizer = make_optimizer(base, self.net.parameters())
        self.active = torch.ones(self.size, dtype=torch.bool)
        #: this epoch's exploration (TrainConfig.epsilon_at, set by train_epoch)
        self.epsilon = base.epsilon_at(None)
        self.compiled = None
        if base.compile:  # the same epoch as one compiled program (compiled.py)
            from protocolscope.training.compiled import compile_learner

            self.compiled = compile_learner(self)

    @property
    def target(self) -> torch.nn.Module | None:
        """The target network of a Q-learning algorithm (None for others)."""
        return getattr(self.algorithm, "target", None)

    def train_epoch(self, generators: Generators, epoch: int | None = None
                    ) -> tuple[Tensor, Tensor]:
        """Play one batch per run with exploration and the training channel, take one
        step; ``epoch`` (0-based) runs the algorithm's between-epoch hook first (the
        target network's reset).  Returns (S,) losses and (S,) mean episode rewards,
        as tensors: no host sync here."""
        cfg, algo = self.config, self.algorithm
        if epoch is not None:
            algo.before_epoch(self.net, epoch)
        self.epsilon = cfg.epsilon_at(epoch)
        self.dru.sigma = cfg.sigma_at(epoch)
        self.net.train()
        if getattr(algo, "own_updates", False):  # several steps an epoch (PPO): self.step
            losses, trace = algo.update(self, generators)
            rewards = trace.episode_reward.view(self.size, -1).mean(1)
        elif self.compiled is not None:
            total, losses, rewards = self.compiled.forward(generators)
            self.compiled.update(total)
        else:
            total, losses, rewards = self.epoch_loss(generators)
            apply_update(cfg, self.optimizer, total, list(self.net.parameters()),
                         lambda ps, norm: clip_per_member(ps, self.size, norm))
        return losses.detach(), rewards

    def step(self, losses: Tensor) -> None:
        """One optimiser step on (S,) each run's loss (a diverged run's left out), for an
        algorithm that takes several steps an epoch (``own_updates``)."""
        total = torch.where(self.active, losses, torch.zeros_like(losses)).sum()
        if self.compiled is not None:
            self.compiled.update(total)
            return
        apply_update(self.config, self.optimizer, total, list(self.net.parameters()),
                     lambda ps, norm: clip_per_member(ps, self.size, norm))

    def compiled_function(self, fn):
        """``fn`` compiled when the run trains compiled (``TrainConfig.compile``), else
        ``fn``: for a loss an ``own_updates`` algorithm computes several times an epoch."""
        return fn if self.compiled is None else self.compiled.function(fn)

    def epoch_loss(self, generators: Generators, batch: GameBatch | None = None
                   ) -> tuple[Tensor, Tensor, Tensor]:
        """One batch per run played and scored: (the loss to minimise, (S,) losses,
        (S,) mean episode rewards).  ``batch``: episodes already started (a compiled
        epoch, whose ``generators`` are :class:`~protocolscope.streams.Tape` s)."""
        losses, trace = self.algorithm.epoch_loss(self, generators, batch)
        # a diverged member leaves the loss: where() gives it an exact zero gradient
        total = torch.where(self.active, losses, torch.zeros_like(losses)).sum()
        rewards = trace.episode_reward.view(self.size, -1).mean(1)
        return total, losses, rewards

    def start_from(self, path: str | Path) -> None:
        """Every run's network <- the weights of the checkpoint at ``path`` (``init_from``;
        a population's directory: each run its member of the same seed), its target
        network a copy; the optimiser's state stays empty."""
        from protocolscope.runs.checkpoint import initial_weights
        from protocolscope.runs.rundir import init_checkpoint

        weights = [initial_weights(init_checkpoint(path, c.seed), c, self.game,
                                   member_network(self.net, k).state_dict())
                   for k, c in enumerate(self.configs)]
        load_member_states(self.net, [{"model": w} for w in weights], "model")
        self.algorithm.sync_target(self.net)

    # -------------------------------------------------------------- checkpoints
    def member_network(self, k: int) -> Any:
        """Run k's online network alone, a copy (no optimiser state: what plays)."""
        return member_network(self.net, k)

    def member(self, k: int) -> tuple[Any, Any, _StateDict]:
        """Run k alone: (online network, its extra networks, optimiser state) copies."""
        online = member_network(self.net, k)
        extra = self.algorithm.extra_state(k)
        opt = member_optimizer_state(self.optimizer, self.net, k, online)
        return online, extra, _StateDict(opt)

    def load_members(self, states: Sequence[dict[str, Any]]) -> None:
        """Restore every run from its checkpoint's raw dict (model, extras, optimizer)."""
        load_member_states(self.net, states, "model")
        self.algorithm.load_extra_state(list(states))
        self.optimizer.load_state_dict(
            stack_optimizer_states([d["optimizer"] for d in states], self.net))

