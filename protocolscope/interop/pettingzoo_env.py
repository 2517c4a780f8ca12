"""Every protocolscope game as a PettingZoo ``ParallelEnv`` (docs/ecosystem.md).

The environment is a thin adapter over the batched game engine run with a batch of
one episode: it calls ``game.reset(1, generator)``, ``observe``, ``receive``,
``action_mask`` and ``step`` and never re-implements a rule.  Agents are
``"agent_0" .. "agent_{n-1}"``.  Per agent:

Action space, a :class:`ActionSpace` (a ``gymnasium.spaces.Dict``)::

    {"action": Discrete(n_actions), "message": MultiBinary(message_bits)}

Observation space, a ``gymnasium.spaces.Dict``::

    {"observation": Discrete(obs_size) (switch, parity) or
                    Box(0, 1, obs_shape, float32) (MNIST images),
     "messages":    Box(0, 1, (message_bits,), float32), what the agent receives now,
     "action_mask": MultiBinary(n_actions), int8, 1 = legal now,
     "step":        Discrete(n_steps)}

Message timing: the bits an agent sends with its step-``t`` action are routed by
``game.receive`` and arrive in the step-``t+1`` observations (the ones ``step``
returns).  Whoever does not receive gets zeros (in the switch riddle only the agent
in the room sees the bulb); on the first step everyone gets zeros.

Rewards are the shared team reward, the same number for every agent.  The
episode's end (a Tell in the switch riddle, or the last step) is a termination
for every agent, never a truncation; then ``agents`` becomes ``[]`` and the
observations returned are the last step's, repeated.

Illegal actions (``action_mask`` 0): by default (``illegal_action="noop"``) they are
replaced by action 0, which is legal at every step of every game ("None" in the
switch riddle, "no answer yet" elsewhere), and ``infos[agent]["illegal_action"]``
holds the action that was asked for.  ``illegal_action="raise"`` raises
:class:`~protocolscope.errors.ProtocolscopeError` instead.  An action outside the
action space (action out of range, message not of 0/1 bits) always raises.
``ActionSpace.sample(mask=obs["action_mask"])`` samples legal actions: that is
what ``pettingzoo.test.parallel_api_test`` does with the observation's mask.

Seeding: ``reset(seed=s)`` draws the episode from ``torch.Generator().manual_seed(s)``,
exactly as ``rollout(net, game, 1, torch.Generator().manual_seed(s))`` does; later
``reset()`` calls continue that generator, so a seeded sequence of episodes is
reproducible.  The first ``reset()`` without a seed seeds from fresh entropy
(``gymnasium.utils.seeding``; ``np_random`` and ``np_random_seed`` are set as
PettingZoo expects).  ``options`` are accepted and ignored.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from protocolscope.errors import ProtocolscopeError, require
from protocolscope.games import Game, GameBatch, make_game

try:
    from gymnasium import spaces
    from gymnasium.utils import seeding
    from pettingzoo import ParallelEnv
except ImportError as err:  # pragma: no cover - depends on the environment
    raise ImportError(
        "protocolscope.interop.pettingzoo_env needs pettingzoo and gymnasium: "
        "pip install 'protocolscope[pettingzoo]'"
    ) from err

ILLEGAL_ACTION_MODES = ("noop", "raise")
#: the action every game allows at every step, which an illegal action falls back to
NOOP_ACTION = 0


def agent_name(agent: int) -> str:
    return f"agent_{agent}"


class ActionSpace(spaces.Dict):
    """``Dict({"action": Discrete(n_actions), "message": MultiBinary(bits)})``.

    ``sample(mask=)`` takes, besides gymnasium's dict of masks, the observation's
    flat ``action_mask`` (an int8 array of length ``n_actions``): it then samples a
    legal environment action and free message bits.
    """

    def sample(self, mask: Any = None, probability: Any = None) -> dict[str, Any]:
        if isinstance(mask, np.ndarray):
            mask = {"action": mask.astype(np.int8), "message": None}
        if probability is None:  # gymnasium < 1.0 has no ``probability``
            return super().sample(mask=mask)
        return super().sample(mask=mask, probability=probability)


class ProtocolscopeParallelEnv(ParallelEnv):
    """A protocolscope game as a ``pettingzoo.ParallelEnv`` (see the module docstring).

    Args:
        game: the rules, from :func:`protocolscope.make_game`.
        split: the MNIST data split the digits come from ("train" or "test");
            no effect on the switch riddle and the parity game.
        illegal_action: "noop" (replace by action 0) or "raise".
        render_mode: only ``None`` (no rendering).
    """

    def __init__(
        self,
        game: Game,
        *,
        split: str = "train",
        illegal_action: str = "noop",
        render_mode: str | None = None,
    ) -> None:
        require(isinstance(game, Game), f"game must be a protocolscope Game, got {game!r}")
        require(split in ("train", "test"), f"split must be 'train' or 'test', got {split!r}")
        require(illegal_action in ILLEGAL_ACTION_MODES,
                f"illegal_action must be one of {', '.join(ILLEGAL_ACTION_MODES)}, "
                f"got {illegal_action!r}")
        require(render_mode is None, f"no render modes are supported, got {render_mode!r}")
        self.game = game
        self.split = split
        self.illegal_action = illegal_action
        self.render_mode = render_mode
        self.metadata = {"name": f"protocolscope_{game.name.replace('-', '_')}_v0",
                         "render_modes": [], "is_parallelizable": True}
        self.possible_agents = [agent_name(a) for a in range(game.n_agents)]
        self.agents: list[str] = []
        self.observation_spaces = {a: self._observation_space() for a in self.possible_agents}
        self.action_spaces = {
            a: ActionSpace({"action": spaces.Discrete(game.n_actions),
                            "message": spaces.MultiBinary(game.message_bits)})
            for a in self.possible_agents
        }
        self._generator: torch.Generator | None = None
        self._batch: GameBatch | None = None
        self._t = 0
        self._sent: torch.Tensor | None = None
        self._mask: np.ndarray | None = None  # (n, |U|) bool, legal actions now
        self._observations: dict[str, dict[str, Any]] = {}

    # ------------------------------------------------------------------ spaces
    def _observation_space(self) -> spaces.Dict:
        game = self.game
        if game.obs_kind == "discrete":
            private: spaces.Space = spaces.Discrete(game.obs_size)
        elif game.obs_kind == "vector":  # unbounded floats (an MPE environment's)
            private = spaces.Box(-np.inf, np.inf, tuple(game.obs_shape), np.float32)
        else:
            private = spaces.Box(0.0, 1.0, tuple(game.obs_shape), np.float32)
        return spaces.Dict({
            "observation": private,
            "messages": spaces.Box(0.0, 1.0, (game.message_bits,), np.float32),
            "action_mask": spaces.MultiBinary(game.n_actions),
            "step": spaces.Discrete(game.n_steps),
        })

    def observation_space(self, agent: str) -> spaces.Dict:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> ActionSpace:
        return self.action_spaces[agent]

    # ------------------------------------------------------------------- reset
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
        if seed is not None or self._generator is None:
            self.np_random, self.np_random_seed = seeding.np_random(seed)
            self._generator = torch.Generator().manual_seed(self.np_random_seed % 2**64)
        self._batch = self.game.reset(1, self._generator, split=self.split)
        self._t = 0
        self._sent = None
        self.agents = list(self.possible_agents)
        self._observations = self._observe()
        return self._observations, {a: {} for a in self.agents}

    def _observe(self) -> dict[str, dict[str, Any]]:
        game, batch, t = self.game, self._batch, self._t
        private = game.observe(batch, t)[0]  # (n,) long or (n, C, 28, 28) float
        incoming = game.receive(batch, t, self._sent)[0].numpy().astype(np.float32)
        self._mask = game.action_mask(batch, t)[0].numpy()
        observations = {}
        for a, name in enumerate(self.possible_agents):
            if game.obs_kind == "discrete":
                obs: Any = np.int64(int(private[a]))
            else:
                obs = private[a].numpy().astype(np.float32)
            observations[name] = {
                "observation": obs,
                "messages": incoming[a].copy(),
                "action_mask": self._mask[a].astype(np.int8),
                "step": np.int64(t),
            }
        return observations

    # -------------------------------------------------------------------- step
    def step(self, actions: dict[str, Any]) -> tuple[
        dict[str, dict[str, Any]], dict[str, float], dict[str, bool], dict[str, bool],
        dict[str, dict[str, Any]],
    ]:
        if not self.agents:
            raise ProtocolscopeError("the episode has ended (or never started): call reset()")
        unknown = sorted(set(actions) - set(self.agents))
        require(not unknown, f"no live agent called {unknown[0]!r}" if unknown else "")
        missing = [a for a in self.agents if a not in actions]
        require(not missing, f"step needs an action for every live agent; missing {missing}")
        n, bits = self.game.n_agents, self.game.message_bits
        chosen = torch.zeros(1, n, dtype=torch.long)
        messages = torch.zeros(1, n, bits)
        infos: dict[str, dict[str, Any]] = {a: {} for a in self.agents}
        for a, name in enumerate(self.possible_agents):
            action, message = self._parse(name, actions[name])
            if not self._mask[a, action]:
                if self.illegal_action == "raise":
                    legal = np.flatnonzero(self._mask[a]).tolist()
                    raise ProtocolscopeError(
                        f"{name}: action {action} is not legal at step {self._t} "
                        f"(legal: {legal})"
                    )
                infos[name]["illegal_action"] = action
                action = NOOP_ACTION
            chosen[0, a] = action
            messages[0, a] = torch.from_numpy(message)
        reward, terminal = self.game.step(self._batch, self._t, chosen, messages)
        shared, done = float(reward[0]), bool(terminal[0])
        names = list(self.agents)
        if done:
            self.agents = []
        else:
            self._sent = messages
            self._t += 1
            self._observations = self._observe()
        return (
            dict(self._observations),
            dict.fromkeys(names, shared),
            dict.fromkeys(names, done),
            dict.fromkeys(names, False),
            infos,
        )

    def _parse(self, name: str, value: Any) -> tuple[int, np.ndarray]:
        """(action, message bits as float32) of one agent's action, or a clear error."""
        space = self.action_spaces[name]
        require(isinstance(value, dict) and "action" in value,
                f"{name}: an action is a dict {{'action': int, 'message': bits}}, got {value!r}")
        action, message = value["action"], value.get("message")
        if message is None:
            message = np.zeros(self.game.message_bits, dtype=np.int8)
        message = np.asarray(message)
        require(not isinstance(action, bool) and space["action"].contains(action),
                f"{name}: action must be an integer in 0..{self.game.n_actions - 1}, "
                f"got {action!r}")
        require(space["message"].contains(message),
                f"{name}: message must be {self.game.message_bits} bits (0 or 1), "
                f"got {value['message']!r}")
        return int(action), message.astype(np.float32)

    def close(self) -> None:
        pass


def parallel_env(
    name: str,
    *,
    split: str = "train",
    illegal_action: str = "noop",
    render_mode: str | None = None,
    **options: Any,
) -> ProtocolscopeParallelEnv:
    """The game ``name`` with ``options`` (see ``protocolscope games``) as a ParallelEnv."""
    return ProtocolscopeParallelEnv(make_game(name, **options), split=split,
                                    illegal_action=illegal_action, render_mode=render_mode)
