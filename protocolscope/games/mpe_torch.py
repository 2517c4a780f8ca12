"""The two MPE communication tasks as batched torch worlds (the MPE games' ``engine="torch"``).

A world holds the rules of ``simple_speaker_listener_v4`` or ``simple_reference_v3``
(PettingZoo's ``mpe2``; checked against 1.2.0) for ``B`` episodes at once; their state is a dict of
batch-first tensors (a :class:`~protocolscope.games.base.GameBatch`'s ``state``, so that
batches concatenate), and :meth:`MPEWorld.step` moves every episode and agent in one set
of tensor operations.  What it reproduces of mpe2, operation for operation in float64
(mpe2's own precision; the observations are then cast to float32 as mpe2 casts them):

* the discrete action: ``move = a % moves``, ``word = a // moves`` (``moves`` 5 for an
  agent that moves, 1 for one that does not), move 1..4 the unit push -x, +x, -y, +y
  times the sensitivity 5 (``SimpleEnv._set_action``); the word's one-hot becomes the
  agent's utterance ``c`` (zeros for a silent agent), heard by the others on the next
  observation;
* ``World.integrate_state``: ``pos += vel * dt``, then ``vel = vel * (1 - damping) +
  (force / mass) * dt`` with ``dt = 0.1``, ``damping = 0.25``, ``mass = 1`` and no
  ``max_speed``, no motor or communication noise (the scenarios set none);
* no contact forces: every agent and landmark of both scenarios has ``collide = False``,
  so ``World.get_collision_force`` returns none and two agents pass through each other;
* the scenarios' observations and rewards (:class:`SpeakerListenerWorld`,
  :class:`ReferenceWorld`).

What it does not reproduce: the initial states.  mpe2 draws them from numpy's generator
seeded per episode (``env.reset(seed=s)``: a goal landmark, then each agent's and
landmark's position uniform in [-1, 1]^2); :meth:`MPEWorld.draw` draws the same
distribution from a torch generator, so no episode of one engine is an episode of the
other.  :meth:`MPEWorld.initial` builds a state from given positions and goals (mpe2's, to
compare the two step for step: ``tests/test_mpe_torch.py``).  This module never imports
mpe2.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import Tensor

from protocolscope.errors import require

#: mpe2's physics (``mpe2/_mpe_utils/core.py``: ``World.dt``, ``World.damping``,
#: ``Entity.initial_mass``; ``simple_env.py``: ``sensitivity`` when ``accel`` is None)
DT, DAMPING, MASS, SENSITIVITY = 0.1, 0.25, 1.0, 5.0
#: the discrete move -> its unit push: 0 idle, 1 -x, 2 +x, 3 -y, 4 +y (``_set_action``)
DIRECTIONS = ((0.0, 0.0), (-1.0, 0.0), (1.0, 0.0), (0.0, -1.0), (0.0, 1.0))
N_LANDMARKS = 3
#: the entries of a world's state (each batch-first; positions and velocities float64)
WORLD_KEYS = ("agent_pos", "agent_vel", "landmark_pos", "goal", "comm")


@dataclass(frozen=True)
class Discrete:
    """An action space of ``n`` actions, named as gymnasium's so that
    :class:`~protocolscope.games.parallel_env.ParallelEnvGame` reads a world's spaces as
    it reads one copy of the PettingZoo environment's."""

    n: int


@dataclass(frozen=True)
class Box:
    """An observation space of shape ``shape`` (gymnasium's name, for the same reason)."""

    shape: tuple[int, ...]


class MPEWorld:
    """The rules of ``B`` episodes of one MPE task; the state lives in a dict of tensors.

    A subclass names the agents, which of them move and which speak, the utterance size
    ``dim_c``, the landmark colours and each agent's observation size, and defines
    :meth:`draw_goals`, :meth:`observe` and :meth:`rewards`.  The world also answers
    PettingZoo's ``possible_agents``, ``action_space(name)`` and
    ``observation_space(name)`` with the environment's spaces.
    """

    agent_names: ClassVar[tuple[str, ...]]
    movable: ClassVar[tuple[bool, ...]]
    silent: ClassVar[tuple[bool, ...]]
    dim_c: ClassVar[int]
    colours: ClassVar[tuple[tuple[float, float, float], ...]]
    obs_dims: ClassVar[tuple[int, ...]]

    def __init__(self) -> None:
        self.n_agents = len(self.agent_names)
        self.d_raw = max(self.obs_dims)
        #: (n,) each agent's moves: 5 for one that moves, else 1 (its action is the word)
        self.moves = torch.tensor([len(DIRECTIONS) if m else 1 for m in self.movable])
        # the velocity change of each move, in mpe2's order of operations: u = direction *
        # sensitivity, then (force / mass) * dt (0.5 exactly in float64 for a push)
        directions = torch.tensor(DIRECTIONS, dtype=torch.float64)
        self.kick = ((directions * SENSITIVITY) / MASS) * DT  # (5, 2)
        #: (n, dim_c, dim_c): agent a saying word w utters utterance[a, w] (zeros: silent)
        speaks = torch.tensor([not s for s in self.silent], dtype=torch.float64)
        self.utterance = torch.eye(self.dim_c, dtype=torch.float64) * speaks[:, None, None]
        self.colour = torch.tensor(self.colours, dtype=torch.float64)  # (3, 3)
        self._movable = torch.tensor(self.movable, dtype=torch.float64)[:, None]
        self._agents = torch.arange(self.n_agents)

    # ---------------------------------------------------------- PettingZoo's spaces
    @property
    def possible_agents(self) -> list[str]:
        return list(self.agent_names)

    def action_space(self, name: str) -> Discrete:
        """The environment's discrete actions: moves x words (``SimpleEnv.__init__``)."""
        a = self.agent_names.index(name)
        return Discrete(int(self.moves[a]) * (1 if self.silent[a] else self.dim_c))

    def observation_space(self, name: str) -> Box:
        return Box((self.obs_dims[self.agent_names.index(name)],))

    # ------------------------------------------------------------------- states
    def draw_goals(self, batch_size: int, generator: torch.Generator) -> Tensor:
        """(B, n) the landmark whose colour each agent sees (-1: none), drawn uniformly."""
        raise NotImplementedError

    def draw(self, batch_size: int, generator: torch.Generator) -> dict[str, Tensor]:
        """``batch_size`` initial states from ``generator``: mpe2's distribution (the goals
        uniform over the landmarks, every position uniform in [-1, 1]^2, at rest, silent),
        not its numbers (those come from numpy's generator seeded per episode)."""
        require(isinstance(batch_size, int) and batch_size > 0,
                f"batch size must be a positive integer, got {batch_size!r}")
        goal = self.draw_goals(batch_size, generator)
        agents = torch.rand(batch_size, self.n_agents, 2, generator=generator,
                            dtype=torch.float64) * 2 - 1
        landmarks = torch.rand(batch_size, N_LANDMARKS, 2, generator=generator,
                               dtype=torch.float64) * 2 - 1
        return self.initial(goal, agents, landmarks)

    def initial(self, goal: Tensor, agent_pos: Tensor, landmark_pos: Tensor,
                agent_vel: Tensor | None = None) -> dict[str, Tensor]:
        """A state from given goals and positions (e.g. those of mpe2 environments).

        Parameters
        ----------
        goal : Tensor
            (B, n) long: the landmark whose colour each agent sees (mpe2's ``goal_b``),
            -1 for an agent that has none.
        agent_pos, landmark_pos : Tensor
            (B, n, 2) and (B, 3, 2) positions.
        agent_vel : Tensor, optional
            (B, n, 2) velocities (zeros, as after a reset, when left out); an agent that
            does not move has none.

        Returns
        -------
        dict of str to Tensor
            The state (:data:`WORLD_KEYS`), every agent silent so far.
        """
        b = agent_pos.shape[0]
        require(tuple(agent_pos.shape) == (b, self.n_agents, 2)
                and tuple(landmark_pos.shape) == (b, N_LANDMARKS, 2)
                and tuple(goal.shape) == (b, self.n_agents),
                f"a state of {self.n_agents} agents and {N_LANDMARKS} landmarks needs goals "
                f"(B, {self.n_agents}), agent positions (B, {self.n_agents}, 2) and landmark "
                f"positions (B, {N_LANDMARKS}, 2); got {tuple(goal.shape)}, "
                f"{tuple(agent_pos.shape)}, {tuple(landmark_pos.shape)}")
        pos = agent_pos.to(torch.float64)
        vel = torch.zeros_like(pos) if agent_vel is None else agent_vel.to(torch.float64)
        return {"agent_pos": pos.clone(), "agent_vel": vel * self._movable,
                "landmark_pos": landmark_pos.to(torch.float64).clone(),
                "goal": goal.long().clone(),
                "comm": torch.zeros(b, self.n_agents, self.dim_c, dtype=torch.float64)}

    # ------------------------------------------------------------------- the rules
    def step(self, state: dict[str, Tensor], actions: Tensor) -> Tensor:
        """Apply the environment actions (B, n) (``move + moves * word``) to every episode,
        writing the new positions, velocities and utterances into ``state``; return the
        agents' rewards (B, n), float64, as mpe2 computes them after its world step.

        An agent that does not move has move 0 (``a % 1``): no push, and its velocity
        stays zero, so one update serves all agents.
        """
        move = actions % self.moves
        word = actions // self.moves
        pos, vel = state["agent_pos"], state["agent_vel"]
        state["agent_pos"] = pos + vel * DT  # integrate_state: the old velocity first
        state["agent_vel"] = vel * (1 - DAMPING) + self.kick[move]
        state["comm"] = self.utterance[self._agents, word]
        return self.rewards(state)

    def relative_landmarks(self, state: dict[str, Tensor]) -> Tensor:
        """(B, n, 6) each landmark's position less the agent's, landmark-major (mpe2's
        ``entity.state.p_pos - agent.state.p_pos`` for each landmark in turn)."""
        rel = state["landmark_pos"][:, None] - state["agent_pos"][:, :, None]
        return rel.flatten(2)

    def observe(self, state: dict[str, Tensor]) -> Tensor:
        """(B, n, d_raw) float32: each agent's observation, zero-padded to the longest."""
        raise NotImplementedError

    def rewards(self, state: dict[str, Tensor]) -> Tensor:
        """(B, n) float64: each agent's reward in ``state``."""
        raise NotImplementedError


class SpeakerListenerWorld(MPEWorld):
    """``simple_speaker_listener_v4``: a speaker that sees the goal landmark's colour and
    does not move; a silent listener that moves.

    Observations: the speaker's is the goal landmark's colour (3); the listener's its
    velocity (2), the landmarks relative to it (6) and the speaker's utterance (3).  Both
    agents' reward is minus the listener's squared distance to the goal landmark.
    """

    agent_names = ("speaker_0", "listener_0")
    movable = (False, True)
    silent = (False, True)
    dim_c = 3
    colours = ((0.65, 0.15, 0.15), (0.15, 0.65, 0.15), (0.15, 0.15, 0.65))
    obs_dims = (3, 11)

    def __init__(self) -> None:
        super().__init__()
        # the speaker's observation, padded: its row of the raw observations per goal
        self._speaker_rows = torch.nn.functional.pad(self.colour, (0, self.d_raw - 3))

    def draw_goals(self, batch_size: int, generator: torch.Generator) -> Tensor:
        goal = torch.randint(0, N_LANDMARKS, (batch_size,), generator=generator)
        return torch.stack([goal, torch.full_like(goal, -1)], dim=1)

    def observe(self, state: dict[str, Tensor]) -> Tensor:
        speaker = self._speaker_rows[state["goal"][:, 0]]
        listener = torch.cat([state["agent_vel"][:, 1], self.relative_landmarks(state)[:, 1],
                              state["comm"][:, 0]], dim=-1)
        return torch.stack([speaker, listener], dim=1).float()

    def rewards(self, state: dict[str, Tensor]) -> Tensor:
        b = state["goal"].shape[0]
        goal = state["landmark_pos"][torch.arange(b), state["goal"][:, 0]]
        dist2 = (state["agent_pos"][:, 1] - goal).square().sum(-1)
        return (-dist2)[:, None].expand(b, self.n_agents)


class ReferenceWorld(MPEWorld):
    """``simple_reference_v3``: two agents that move and speak, each seeing the colour of
    the landmark its partner must reach.

    Observations: velocity (2), the landmarks relative to the agent (6), the colour of its
    partner's goal (3), the partner's utterance (10).  Rewards with mpe2's default
    ``local_ratio = 0.5``: agent i's local reward ``l_i`` is minus its partner's distance
    to the landmark i sees, the global reward ``g`` the mean of the two, and agent i gets
    ``g * (1 - 0.5) + l_i * 0.5`` (the two average to ``g``).
    """

    agent_names = ("agent_0", "agent_1")
    movable = (True, True)
    silent = (False, False)
    dim_c = 10
    colours = ((0.75, 0.25, 0.25), (0.25, 0.75, 0.25), (0.25, 0.25, 0.75))
    obs_dims = (21, 21)
    #: simple_reference_v3's default weight of the local reward (protocolscope's default)
    local_ratio = 0.5

    def draw_goals(self, batch_size: int, generator: torch.Generator) -> Tensor:
        return torch.randint(0, N_LANDMARKS, (batch_size, self.n_agents), generator=generator)

    def observe(self, state: dict[str, Tensor]) -> Tensor:
        return torch.cat([state["agent_vel"], self.relative_landmarks(state),
                          self.colour[state["goal"]], state["comm"].flip(1)], dim=-1).float()

    def rewards(self, state: dict[str, Tensor]) -> Tensor:
        goal = state["landmark_pos"].gather(1, state["goal"][:, :, None].expand(-1, -1, 2))
        local = -(state["agent_pos"].flip(1) - goal).square().sum(-1).sqrt()  # (B, 2)
        total = local[:, 0] + local[:, 1]  # global_reward: sum over the agents, then mean
        g = (total / self.n_agents)[:, None]
        return g * (1 - self.local_ratio) + local * self.local_ratio
