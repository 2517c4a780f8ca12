"""The communication tasks of the multi-agent particle environments (PettingZoo's ``mpe2``).

``mpe-speaker-listener`` is ``simple_speaker_listener_v4``: a static speaker sees the goal
landmark's colour and says one of 3 words; the listener sees its velocity, the three
landmarks' positions and the word, and is rewarded by minus its squared distance to the
goal at every step.  ``mpe-reference`` is ``simple_reference_v3``: each of two agents sees
the colour of its partner's goal, says one of 10 words and moves (50 actions = 5 moves x
10 words); the team reward is minus the mean of the two distances to the goals.  Both run
``n_steps`` (the environments' ``max_cycles``, 25) steps, truncated, never terminated.

Both are :class:`~protocolscope.games.parallel_env.ParallelEnvGame` s.  The option
``engine`` says what plays the steps: ``"mpe2"`` (the default, with which the shipped
checkpoints were trained) runs ``B`` copies of the environment, its own code stepping
each copy in turn; ``"torch"`` runs the batched world of
:mod:`protocolscope.games.mpe_torch` (mpe2's dynamics, observations and rewards, all
episodes in one set of tensor operations a step, no mpe2 needed).  The torch engine draws
its initial states from the batch's generator: numpy's per-episode seeding cannot be
replayed, so its episodes are not mpe2's (its ``seed`` state is -1).  Their normalisation
(docs/games.md) runs from a scripted listener that goes to the landmarks' centroid
without listening (``reference_low``, the best a listener can do without the goal, to a
first approximation) to one that goes to the goal named by a scripted speaker
(``reference_high``); both are measured by :func:`reference_returns`, for each engine on
its own episodes (:data:`REFERENCES`).
"""

from __future__ import annotations

import importlib.util
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from protocolscope.errors import require
from protocolscope.games.base import FeatureSpec, GameBatch, OptionSpec, StateSpec
from protocolscope.games.mpe_torch import (
    WORLD_KEYS,
    MPEWorld,
    ReferenceWorld,
    SpeakerListenerWorld,
)
from protocolscope.games.parallel_env import (
    EnvDeclaration,
    MessageRoute,
    ParallelEnvGame,
    word_bits,
)

INSTALL_HINT = "pip install 'protocolscope[mpe]' (or pip install mpe2)"
N_LANDMARKS = 3
#: the scripted controller: push along the axis of the larger error ``target - LEAD * vel``
#: (LEAD anticipates the glide: MPE velocities decay by 0.25 a step), idle within DEADBAND.
#: LEAD is the best of 0, 0.2, 0.35, 0.5, 0.7 on 200 test episodes of each game (seed 1,
#: analysis/paper/mpe_references.py --tune 200: high -9.16 / -8.33 against -9.24 / -8.75 at 0.35).
LEAD, DEADBAND = 0.2, 0.04
#: who speaks: the learned agents, or reference_high's script (a diagnosis of the listeners)
SPEAKERS = ("learned", "scripted")
#: what plays the steps: B copies of the mpe2 environment, or the batched torch world
ENGINES = ("mpe2", "torch")
#: how a listener hears a training message (ParallelEnvGame.hearing; docs/games.md)
HEARING_RULES = ("sent", "expected")


def _speaker_listener(**kwargs: Any) -> Any:
    from mpe2 import simple_speaker_listener_v4

    return simple_speaker_listener_v4.parallel_env(**kwargs)


def _reference(**kwargs: Any) -> Any:
    from mpe2 import simple_reference_v3

    return simple_reference_v3.parallel_env(**kwargs)


class MPEGame(ParallelEnvGame):
    """An MPE communication task: the options, the goals, the scripted references and the
    choice of engine (mpe2's environment copies, or :mod:`~protocolscope.games.mpe_torch`'s
    batched world)."""

    options = ()  # set by the subclasses
    #: where each agent's raw observation holds the goal colour it sees ("colour": agent ->
    #: slice) and, for a mover, its velocity and the landmarks' relative positions
    #: ("moves": agent -> (velocity start, landmarks start))
    layout: ClassVar[dict[str, Any]]
    #: the task's batched torch world (engine="torch")
    world_class: ClassVar[type[MPEWorld]]
    #: a game built without __init__ (analysis/paper/mpe_references.py) plays mpe2
    engine = "mpe2"
    world: MPEWorld | None = None

    def __init__(self, n_steps: int = 25, speaker: str = "learned",
                 engine: str = "mpe2", hearing: str = "sent") -> None:
        require(speaker in SPEAKERS,
                f"{self.name}: speaker must be one of {', '.join(SPEAKERS)}, got {speaker!r}")
        require(engine in ENGINES,
                f"{self.name}: engine must be one of {', '.join(ENGINES)}, got {engine!r}")
        require(hearing in HEARING_RULES,
                f"{self.name}: hearing must be one of {', '.join(HEARING_RULES)}, got {hearing!r}")
        self.engine = engine
        self.hearing = hearing
        self.world = self.world_class() if engine == "torch" else None
        self.speaker = "learned"  # the references are measured with the learned channel
        self.scripted_speakers = False
        self._setup(n_steps)
        measured = REFERENCES[engine].get((self.name, n_steps))
        if measured is not None:
            self.reference_low, self.reference_high = measured
        else:  # another horizon: measure the references now (deterministic, a few seconds)
            self.reference_low = self.reference_high = 0.0
            low, high = reference_returns(self, episodes=REFERENCE_EPISODES, seed=0)
            self.reference_low, self.reference_high = low.mean, high.mean
        self.speaker = speaker
        self.scripted_speakers = speaker == "scripted"

    def script(self, raw: Tensor) -> Tensor:
        """With ``speaker="scripted"`` every speaker says the landmark whose colour it sees
        (``reference_high``'s speaker): the listeners learn to use a perfect code."""
        return word_bits(self.goals(raw).clamp(min=0), self.message_bits)

    @classmethod
    def available(cls, engine: str = "mpe2") -> bool:
        """Whether the game can be built with ``engine``: the torch engine always, mpe2's
        when mpe2 is installed (``protocolscope rollout``, which builds the default game,
        skips it without)."""
        return engine == "torch" or importlib.util.find_spec("mpe2") is not None

    def env_kwargs(self) -> dict[str, Any]:
        return {"max_cycles": self.n_steps}

    def _new_env(self) -> Any:
        if self.world is not None:  # the torch world answers the spaces one copy would
            return self.world
        return super()._new_env()

    # ------------------------------------------------------------ the torch engine
    def reset(self, batch_size: int, generator: torch.Generator, split: str = "train") -> GameBatch:
        """Start ``batch_size`` episodes: mpe2 copies reset with seeds drawn from
        ``generator`` (even for training, odd for ``split="test"``), or, with the torch
        engine, initial states drawn from ``generator`` itself (continuous draws: a test
        episode is a training episode with probability 0)."""
        if self.world is None:
            return super().reset(batch_size, generator, split)
        self._new_batch(batch_size, generator, split)  # the checks, before any draw
        return self.start(self.world.draw(batch_size, generator), generator, split)

    def start(self, world_state: dict[str, Tensor], generator: torch.Generator,
              split: str = "train") -> GameBatch:
        """A batch of the torch engine that starts from ``world_state``.

        Parameters
        ----------
        world_state : dict of str to Tensor
            A state of the game's world (:meth:`MPEWorld.draw` or :meth:`MPEWorld.initial`,
            e.g. from mpe2 environments' positions and goals).
        generator : torch.Generator
            The batch's generator.
        split : str
            ``"train"`` or ``"test"``.

        Returns
        -------
        GameBatch
            The batch, with the state entries of the mpe2 engine's (``seed`` -1: no
            environment seed) and the world's (:data:`~protocolscope.games.mpe_torch.WORLD_KEYS`).
        """
        require(self.world is not None,
                f"{self.name}: start() is the torch engine's; build the game with "
                "engine='torch'")
        assert self.world is not None
        b = world_state["agent_pos"].shape[0]
        batch = self._new_batch(b, generator, split)
        batch.state.update(world_state)
        raw = self.world.observe(world_state)
        batch.state["seed"] = torch.full((b,), -1, dtype=torch.long)
        batch.state["raw"] = raw
        batch.state["live"] = torch.ones(b, self.n_agents, dtype=torch.bool)
        batch.state["words"] = torch.full((b, self.n_steps, self.n_agents), -1,
                                          dtype=torch.long)
        batch.state["messages"] = torch.zeros(b, self.n_steps, self.n_agents,
                                              self.message_bits)
        batch.state.update(self.reset_state(raw))
        return batch

    def step(
        self, batch: GameBatch, t: int, actions: Tensor, messages: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """The adapter's step (:meth:`ParallelEnvGame.step`); with the torch engine every
        running episode moves in one call of the world, with the same words written in,
        the same team reward (the agents' mean, shifted by ``-reference_low / n_steps``)
        and the same end (truncated at ``n_steps``, never earlier)."""
        if self.world is None:
            return super().step(batch, t, actions, messages)
        state = batch.state
        if self.scripted_speakers:
            messages = self.script(state["raw"])
        if messages is not None:
            state["messages"][:, t] = messages.detach().float()
            said = self.words(messages.detach())
            state["words"][:, t] = torch.where(self._vocab_said > 1, said, -1)
        env_actions = self.env_actions(actions, None if messages is None
                                       else messages.detach())
        running = ~batch.done
        before = {k: state[k] for k in (*WORLD_KEYS, "raw")}
        team = self.world.step(state, env_actions).mean(-1).float()
        state["raw"] = self.world.observe(state)
        if not bool(running.all()):  # an episode that has ended stays as it was
            for key, old in before.items():
                keep = running.view(-1, *([1] * (old.dim() - 1)))
                state[key] = torch.where(keep, state[key], old)
        ended = running & (t == self.n_steps - 1)
        state["live"] = state["live"] & ~ended[:, None]
        # the adapter's shift: -reference_low / T on every step of a running episode
        reward = torch.where(running, team - self.reference_low / self.n_steps, 0.0)
        batch.done = batch.done | ended
        return reward, ended

    def goals(self, raw: Tensor) -> Tensor:
        """(B, n) the landmark whose colour each agent sees (-1: none), from the first
        observations: the landmark colours are distinct in their largest channel."""
        seen = torch.full(raw.shape[:2], -1, dtype=torch.long)
        for a, (start, stop) in self.layout["colour"].items():
            seen[:, a] = raw[:, a, start:stop].argmax(-1)
        return seen

    def targets(self, goals: Tensor) -> Tensor:
        """(B, n) the landmark each agent must reach (-1: it does not move)."""
        raise NotImplementedError

    def reset_state(self, raw: Tensor) -> dict[str, Tensor]:
        goals = self.goals(raw)
        return {"goal": goals, "target": self.targets(goals)}

    def reset_state_names(self) -> tuple[str, ...]:
        return ("goal", "target")

    # ------------------------------------------------------- descriptions for analysis
    def state_specs(self) -> tuple[StateSpec, ...]:
        n, t = self.n_agents, self.n_steps
        return (StateSpec("seed", (), n_values=None,
                          help="the environment seed (-1: the torch engine's episodes have "
                               "none)"),
                StateSpec("words", (t, n), n_values=None, per_step=True,
                          help="the word each agent said (-1: it has no words)"),
                StateSpec("goal", (n,), n_values=N_LANDMARKS,
                          help="the landmark whose colour each agent sees (-1: none)"),
                StateSpec("target", (n,), n_values=N_LANDMARKS,
                          help="the landmark each agent must reach (-1: it does not move)"))

    def feature_specs(self) -> tuple[FeatureSpec, ...]:
        return (FeatureSpec("goal", n_values=N_LANDMARKS,
                            help="the landmark whose colour the agent sees (-1: none)"),
                FeatureSpec("target", observed=False, n_values=N_LANDMARKS,
                            help="the landmark the agent must reach (-1: it does not move)"),
                # a feature that changes within an episode makes the analyses count one
                # sample per heard word ("step"), not a 24-word code per episode
                FeatureSpec("step", n_values=self.n_steps, help="the time step"))

    def features(
        self,
        state: Mapping[str, np.ndarray],
        shape: tuple[int, int, int],
        observations: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        e, t, n = shape
        out = {}
        for name in ("goal", "target"):
            value = np.asarray(state.get(name, np.zeros((0,))))
            if value.shape == (e, n):
                out[name] = np.broadcast_to(value.astype(np.int64)[:, None, :], (e, t, n))
        if out:
            out["step"] = np.broadcast_to(np.arange(t)[None, :, None], (e, t, n))
        return out


class MPESpeakerListener(MPEGame):
    name = "mpe-speaker-listener"
    description = ("mpe2 simple_speaker_listener_v4: a speaker names the goal colour in 1 of "
                   "3 words, a listener moves to it (needs mpe2, or engine=torch)")
    options = (OptionSpec("n_steps", 25, "steps per episode (the environment's max_cycles)"),
               OptionSpec("speaker", "learned", "'learned', or 'scripted': every speaker says "
                          "the landmark it sees (the listeners' ceiling, docs/games.md)"),
               OptionSpec("engine", "mpe2", "'mpe2': B copies of the mpe2 environment; "
                          "'torch': the same task as one batched torch world (no mpe2 "
                          "needed; its own initial states, docs/games.md)"),
               OptionSpec("hearing", "sent", "how a listener hears a training message: 'sent', "
                          "its values as sent; 'expected', the expected bits of the word "
                          "the environment would deliver, so that the patterns past the "
                          "vocabulary cost in training what they cost at execution "
                          "(docs/games.md)"))
    declaration = EnvDeclaration(
        make=_speaker_listener,
        routes=(MessageRoute("speaker_0", "listener_0", vocab=3, obs_slice=(8, 11)),),
        install_hint=INSTALL_HINT)
    layout: ClassVar[dict[str, Any]] = {"colour": {0: (0, 3)}, "moves": {1: (0, 2)}}
    world_class = SpeakerListenerWorld

    def targets(self, goals: Tensor) -> Tensor:
        return torch.stack([torch.full_like(goals[:, 0], -1), goals[:, 0]], dim=1)


class MPEReference(MPEGame):
    name = "mpe-reference"
    description = ("mpe2 simple_reference_v3: two agents, each names its partner's goal "
                   "colour in 1 of 10 words and moves to its own (needs mpe2, or "
                   "engine=torch)")
    options = MPESpeakerListener.options
    declaration = EnvDeclaration(
        make=_reference,
        routes=(MessageRoute("agent_0", "agent_1", vocab=10, obs_slice=(11, 21)),
                MessageRoute("agent_1", "agent_0", vocab=10, obs_slice=(11, 21))),
        install_hint=INSTALL_HINT)
    layout: ClassVar[dict[str, Any]] = {"colour": {0: (8, 11), 1: (8, 11)},
                                        "moves": {0: (0, 2), 1: (0, 2)}}
    world_class = ReferenceWorld

    def targets(self, goals: Tensor) -> Tensor:
        return goals.flip(1)  # each agent sees its partner's goal


# --------------------------------------------------------------------- the references
REFERENCE_EPISODES = 1000


class Returns:
    """Mean and sample standard deviation of some episodes' team returns."""

    def __init__(self, returns: Tensor) -> None:
        self.returns = returns
        self.mean = float(returns.mean())
        self.std = float(returns.std()) if returns.numel() > 1 else 0.0

    def __repr__(self) -> str:
        return f"Returns(mean={self.mean:.4f}, std={self.std:.4f}, n={self.returns.numel()})"


def _controller(rel: Tensor, vel: Tensor) -> Tensor:
    """(B, 2) target position relative to the agent, (B, 2) velocity -> (B,) MPE move
    (0 idle, 1 -x, 2 +x, 3 -y, 4 +y)."""
    err = rel - LEAD * vel
    along_x = err[:, 0].abs() >= err[:, 1].abs()
    move = torch.where(along_x, torch.where(err[:, 0] > 0, 2, 1),
                       torch.where(err[:, 1] > 0, 4, 3))
    return torch.where(err.abs().amax(-1) < DEADBAND, 0, move)


def reference_returns(game: MPEGame, episodes: int = REFERENCE_EPISODES,
                      seed: int = 0) -> tuple[Returns, Returns]:
    """The environment's own team returns of the two scripted references (the torch
    engine's world's, for a game with ``engine="torch"``).

    ``low``: every mover goes to the centroid of the landmarks and every speaker says
    word 0 (no information).  ``high``: every speaker says the landmark it sees (word =
    landmark index) and every mover goes to the landmark it hears of.  Episode ``i`` is the
    ``i``-th of ``game.reset(episodes, torch.Generator().manual_seed(seed), "test")``.
    """
    require(isinstance(episodes, int) and episodes > 0,
            f"episodes must be a positive integer, got {episodes!r}")
    out = []
    for informed in (False, True):
        gen = torch.Generator().manual_seed(seed)
        batch = game.reset(episodes, gen, split="test")
        total = torch.zeros(episodes)
        goals = batch.state["goal"]
        for t in range(game.n_steps):
            raw = batch.state["raw"]
            actions = torch.zeros(episodes, game.n_agents, dtype=torch.long)
            for a, (vel, lm) in game.layout["moves"].items():
                rel = raw[:, a, lm:lm + 2 * N_LANDMARKS].reshape(episodes, N_LANDMARKS, 2)
                if informed:  # the word heard is the landmark: the listener's heard bits
                    word = (game.heard_bits(raw)[:, a] * (2 ** torch.arange(
                        game.message_bits))).sum(-1).long().clamp(max=N_LANDMARKS - 1)
                    target = rel[torch.arange(episodes), word]
                    if t == 0:  # nothing heard yet: stay put
                        target = torch.zeros_like(target)
                else:
                    target = rel.mean(1)
                actions[:, a] = _controller(target, raw[:, a, vel:vel + 2])
            said = goals.clamp(min=0) if informed else torch.zeros_like(goals)
            bits = word_bits(said, game.message_bits)
            reward, _ = game.step(batch, t, actions, bits)
            total += reward
        total += game.reference_low  # the environment's own return: undo the shift
        out.append(Returns(total))
    return out[0], out[1]


#: (name, n_steps) -> the (low, high) means of reference_returns(game, 1000, seed=0), measured
#: by analysis/paper/mpe_references.py (their std over episodes: docs/games.md); another horizon
#: is measured when its game is built
REFERENCE_DEFAULTS: dict[tuple[str, int], tuple[float, float]] = {
    ("mpe-speaker-listener", 25): (-14.916627, -8.237120),
    ("mpe-reference", 25): (-17.117109, -8.332098),
}
#: the same for engine="torch": reference_returns(make_game(name, engine="torch"), 1000,
#: seed=0), on the torch engine's own initial states (docs/games.md gives the command)
TORCH_REFERENCE_DEFAULTS: dict[tuple[str, int], tuple[float, float]] = {
    ("mpe-speaker-listener", 25): (-14.892412, -8.649832),
    ("mpe-reference", 25): (-17.224594, -8.387573),
}
#: engine -> its references: each engine is normalised on its own episodes
REFERENCES = {"mpe2": REFERENCE_DEFAULTS, "torch": TORCH_REFERENCE_DEFAULTS}
