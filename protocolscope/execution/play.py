"""Playing a policy at execution: the one play loop behind evaluation, episode sampling,
interventions, causal influence and scripted play.

:func:`play` is :func:`protocolscope.algorithms.rollout.rollout` (the engine training plays
too) at execution: greedy actions (epsilon 0), no autograd, batch norm in eval mode, the
held-out split by default.  It takes a :class:`~protocolscope.execution.policy.Policy` (a
checkpoint's, or any actor's) and optionally an
:class:`~protocolscope.execution.policy.Intervention` on what the agents hear, and a ``branch``
callback that is shown, at every step, what the policy would score with every message
of ``branch_values`` heard instead (causal influence).  :func:`sample_episodes` records
what :func:`play` played as an :class:`~protocolscope.episodes.Episodes`, with the game's
description in it, so that reading the record never needs the game.  :func:`make_game`
(the games' registry, re-exported) builds the registered game a scripted policy plays in.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from protocolscope.algorithms import get_channel
from protocolscope.algorithms.base import word_codebook
from protocolscope.algorithms.rollout import Step, StepObserver, Trace, rollout
from protocolscope.episodes import Episodes
from protocolscope.errors import require
from protocolscope.execution.policy import Intervention, Policy, as_policy
from protocolscope.games import make_game
from protocolscope.games.base import Game, GameBatch
from protocolscope.games.describe import describe_game, routing_from_heard
from protocolscope.model.device import generator, module_device, on_device
from protocolscope.version import __version__

__all__ = ["make_game", "play", "record_episodes", "sample_episodes", "load_episodes",
           "random_policy_reward", "check_rollout_request", "receiving_agents"]

if TYPE_CHECKING:
    from protocolscope.runs.checkpoint import Checkpoint

#: ``branch(t, scores, mask, events)``: at step ``t``, (K, B, n, |U|) scores with each of
#: the K values heard, the (B, n, |U|) legal actions and the (B, n) receiving agents of
#: running episodes
BranchCallback = Callable[[int, Tensor, Tensor, Tensor], None]


def check_rollout_request(episodes: int, channel: str,
                          allowed: tuple[str, ...] = ("discrete", "training")) -> None:
    """Validate the episode count and channel of an evaluation or sampling request."""
    require(isinstance(episodes, int) and episodes > 0,
            f"episodes must be a positive integer, got {episodes!r}")
    require(channel in allowed,
            f"channel must be one of {', '.join(map(repr, allowed))}, got {channel!r}")


def receiving_agents(game: Game, batch: GameBatch, t: int) -> Tensor:
    """(B, n) bool: which agents receive a message at step ``t``: those that hear some
    sender (:meth:`Game.heard`, the game's own description of its routing)."""
    return game.heard(batch, t).any(dim=-1)


class Recorder(StepObserver):
    """What an episode record holds, per step (:func:`record_episodes`): who heard whom
    and the observations (before the game steps: its state may move on), then the
    messages as the game says them, their raw values, the Q-values and what was received.
    :attr:`records` holds them stacked once the rollout has finished."""

    def __init__(self, game: Game) -> None:
        self.game = game
        self.cols: dict[str, list[Tensor]] = {
            k: [] for k in ("heard", "observations", "messages", "messages_raw", "q_values",
                            "received", "actions")}
        self.records: dict[str, Tensor] = {}

    def before_act(self, step: Step) -> None:
        self.cols["heard"].append(self.game.heard(step.batch, step.t))
        if self.game.obs_kind == "discrete":
            self.cols["observations"].append(step.obs)

    def after_step(self, step: Step) -> None:
        discrete = step.sent.discrete
        said = self.game.said(step.batch, step.t, discrete)
        self.cols["messages"].append(said)
        # a game that spoke for the agents: its words are the messages, before and after
        self.cols["messages_raw"].append(step.sent.raw if said is discrete else said)
        self.cols["q_values"].append(step.scores.detach())
        self.cols["received"].append(step.incoming.detach())
        self.cols["actions"].append(step.actions)

    def finish(self) -> dict[str, Tensor]:
        self.records = {k: torch.stack(v) for k, v in self.cols.items() if v}
        return {}


class _ReceiverProbe:
    """A game, unchanged, that remembers at each :meth:`receive` who receives and which
    episodes are still running (the rollout calls ``receive`` once per step, before its
    channel hook and the step's observers)."""

    def __init__(self, game: Game) -> None:
        self._game = game
        self.receivers: Tensor | None = None
        self.alive: Tensor | None = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._game, name)

    def receive(self, batch: GameBatch, t: int, sent: Tensor | None) -> Tensor:
        self.receivers = receiving_agents(self._game, batch, t)
        self.alive = ~batch.done
        return self._game.receive(batch, t, sent)


class _Branches(StepObserver):
    """Beside each factual step: the policy's scores with every value of ``values``
    heard by the receiving agents, from the same memory (:meth:`Policy.branch`).

    It keeps its own copy of the policy's memory, stepped with the plain actor call."""

    def __init__(self, policy: Policy, values: Tensor, probe: _ReceiverProbe,
                 callback: BranchCallback) -> None:
        self.policy, self.values, self.probe, self.callback = policy, values, probe, callback
        self.h: Any = None
        self.task: Tensor | None = None

    def before_act(self, step: Step) -> None:
        t, obs, incoming, mask = step.t, step.obs, step.incoming, step.mask
        prev_action, prev_message = step.prev_action, step.prev_message
        actor = self.policy.actor
        if self.h is None:
            self.h = actor.initial_state(obs.shape[0])
        if step.embed_once and t == 0:
            self.task = actor.task_gates(obs)
        events = self.probe.receivers & self.probe.alive.unsqueeze(1)
        if events.any():
            # every receiver hears value v, the others what they heard
            k = self.values.shape[0]
            heard = torch.where(events[None, :, :, None], self.values[:, None, None, :],
                                incoming.unsqueeze(0))
            scores = self.policy.branch(heard, obs, prev_action, self.h, prev_message,
                                        self.task, t)
            self.callback(t, scores.reshape(k, *mask.shape), mask, events)
        _, _, self.h = actor(obs, incoming, prev_action, self.h, prev_message, self.task,
                             step=t)


def play(
    policy: Policy | Checkpoint,
    n_episodes: int,
    seed: int | Sequence[int] = 0,
    *,
    split: str = "test",
    noisy_channel: bool = False,
    intervene: Intervention | None = None,
    branch_values: Tensor | None = None,
    branch: BranchCallback | None = None,
    record: bool = False,
    eval_mode: bool = True,
) -> Trace:
    """Play ``n_episodes`` episodes of ``policy`` greedily, without autograd.

    ``seed`` draws the episodes (``torch.Generator().manual_seed(seed)``: the episodes
    :func:`protocolscope.execution.evaluate` plays); a sequence of seeds plays ``n_episodes`` per
    member of a population actor.  ``noisy_channel`` sends DIAL's messages through the
    noisy training channel instead of the threshold.  ``intervene`` changes what the
    receivers hear (:class:`Intervention`); ``branch`` is called at every step with the
    policy's scores for every row of ``branch_values`` (K, bits) heard by the receivers
    (:data:`BranchCallback`; default: every one of the ``2**bits`` messages).
    ``eval_mode`` puts a module actor in eval mode for the call (batch norm on running
    statistics) and back; without it the actor plays in the mode it is in (evaluation sets
    the mode itself; recalibration plays with the message batch norm in training mode).
    """
    policy = as_policy(policy)
    actor = policy.actor
    game: Any = policy.game
    probe = None
    if intervene is not None or branch is not None:
        probe = game = _ReceiverProbe(policy.game)
    hook = None if intervene is None else intervene.hook(lambda: probe.receivers)
    observers: list[StepObserver] = []
    if branch is not None:
        if branch_values is None:
            branch_values = word_codebook(policy.game.message_bits)
        observers.append(_Branches(policy, branch_values, probe, branch))
    recorder = Recorder(game) if record else None
    if recorder is not None:
        observers.append(recorder)
    was_training = getattr(actor, "training", None) if eval_mode else None
    if was_training is not None:
        actor.eval()
    try:
        device = (module_device(actor) if isinstance(actor, torch.nn.Module)
                  else torch.device("cpu"))
        with torch.inference_mode(), on_device(device):
            gen: torch.Generator | list[torch.Generator] = (
                generator(seed) if isinstance(seed, int) else [generator(s) for s in seed])
            trace = rollout(actor, game, n_episodes, gen,
                            channel=get_channel(policy.method, policy.game.message_bits),
                            dru=policy.dru, noisy_channel=noisy_channel, observers=observers,
                            split=split, channel_hook=hook)
        if recorder is not None:
            trace.records = recorder.records
        return trace
    finally:
        if was_training is not None:
            actor.train(was_training)


def record_episodes(policy: Policy, trace: Trace, game_name: str,
                    meta: dict[str, Any]) -> Episodes:
    """The :class:`Episodes` of a trace :func:`play` recorded (``record=True``) of the game
    registered as ``game_name``, with the game's description (its hidden state, features,
    routing and specs) in it."""
    game = policy.game
    rec = trace.records

    def episode_major(x: Tensor) -> np.ndarray:
        return x.transpose(0, 1).contiguous().cpu().numpy()

    alive = episode_major(trace.alive)
    mask3 = alive[:, :, None]
    state = {k: v.cpu().numpy() for k, v in game.record_state(trace.batch).items()}
    observations = episode_major(rec["observations"]) if "observations" in rec else None
    return Episodes(
        game=game_name,
        game_options=game.config(),
        method=policy.method,
        actions=episode_major(rec["actions"]) * mask3,
        messages=(episode_major(rec["messages"]) * mask3[..., None]).astype(np.uint8),
        messages_raw=episode_major(rec["messages_raw"]).astype(np.float32) * mask3[..., None],
        received=episode_major(rec["received"]).astype(np.float32) * mask3[..., None],
        q_values=episode_major(rec["q_values"]).astype(np.float32) * mask3[..., None],
        rewards=episode_major(trace.rewards).astype(np.float32),
        alive=alive,
        state=state,
        features=game.features(state, alive.shape + (game.n_agents,), observations),
        received_from=routing_from_heard(episode_major(rec["heard"]), alive),
        meta={**meta, "oracle_reward": game.oracle_reward(), **describe_game(game)},
    )


def sample_episodes(
    checkpoint: Checkpoint,
    n_episodes: int = 1000,
    seed: int = 0,
    channel: str = "discrete",
    split: str = "test",
    device: str = "cpu",
) -> Episodes:
    """Roll ``checkpoint``'s policy out greedily and record everything.

    ``channel="discrete"`` is execution (DIAL messages thresholded); ``"training"``
    uses the noisy DRU.  ``split`` picks the MNIST digits (held-out by default).
    ``device`` runs the rollout there (on a copy of the network); the episodes come
    back as NumPy arrays either way.
    """
    check_rollout_request(n_episodes, channel)
    cfg = checkpoint.config
    policy = Policy.from_checkpoint(checkpoint, device)
    policy.actor.eval()  # the sampled network stays in eval mode, as it always has
    trace = play(policy, n_episodes, seed, split=split,
                 noisy_channel=channel == "training", record=True)
    return record_episodes(policy, trace, cfg.game, {
        "seed": seed, "channel": channel, "split": split, "checkpoint": str(checkpoint.path),
        "epoch": checkpoint.epoch, "sigma": cfg.sigma, "version": __version__})


def load_episodes(path: str | Path, n_episodes: int = 1000, seed: int = 0) -> Episodes:
    """Episodes from a path: a ``.npz`` record, a checkpoint, or a run directory.

    A checkpoint (``*.pt``) or a run directory (its ``checkpoint.pt``) is sampled with
    :func:`sample_episodes` (``n_episodes``, ``seed``; greedy, discrete channel, held-out
    split); an ``.npz`` is read with :meth:`Episodes.load`.
    """
    from protocolscope.runs.checkpoint import load_checkpoint
    from protocolscope.runs.rundir import CHECKPOINT_FILE

    path = Path(path)
    if path.is_dir():
        require((path / CHECKPOINT_FILE).is_file(), f"{path}: no {CHECKPOINT_FILE} in it")
        path = path / CHECKPOINT_FILE
    if path.suffix == ".npz":
        return Episodes.load(path)
    return sample_episodes(load_checkpoint(path), n_episodes=n_episodes, seed=seed)


class _RandomActor:
    """Acts and signals uniformly at random: a uniformly random score per action (the
    legal one of highest score is played) and a coin flip per message bit."""

    def __init__(self, game: Game, gen: torch.Generator) -> None:
        self.game, self.gen = game, gen

    def initial_state(self, batch_size: int) -> None:
        return None

    def task_gates(self, obs: Tensor) -> None:
        return None

    def __call__(self, obs: Tensor, heard: Tensor, prev_action: Tensor, state: Any,
                 prev_message: Tensor | None, task: Any, step: int = 0) -> tuple:
        b, n = prev_action.shape
        scores = torch.rand((b, n, self.game.n_actions), generator=self.gen)
        coins = torch.randint(0, 2, (b, n, self.game.message_bits), generator=self.gen)
        return scores, coins.float() - 0.5, None


def random_policy_reward(game: Game, n_episodes: int = 1000, seed: int = 0) -> float:
    """Mean episode reward of agents that act and signal uniformly at random."""
    check_rollout_request(n_episodes, "discrete")
    gen = torch.Generator().manual_seed(seed)
    policy = Policy(_RandomActor(game, gen), game, method="dial")
    with torch.inference_mode():
        trace = rollout(policy.actor, game, n_episodes, gen,
                        channel=get_channel("dial", game.message_bits), dru=policy.dru,
                        split="test")
    return float(trace.episode_reward.mean())
