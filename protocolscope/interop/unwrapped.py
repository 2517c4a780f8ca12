"""A checkpoint of a wrapped environment (:mod:`protocolscope.games.parallel_env`) playing
the original, unwrapped PettingZoo environment through its own API.

Each agent is a :class:`~protocolscope.interop.agents.AgentPolicy` with its own memory.  It sees
only its own observation of the environment, translated by the game's declaration (the
heard slice cut out, the word found there turned into bits); what it says is written into
the environment's action as ``move + moves * word``.  Episode ``i`` is
``env.reset(seed=s_i)`` with the seeds ``game.episode_seeds(n, generator(seed), split)``
that ``evaluate(checkpoint, episodes=n, seed=seed, split=split)`` plays, so both give the
same returns.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from protocolscope.errors import require
from protocolscope.games.parallel_env import ParallelEnvGame
from protocolscope.interop.agents import decentralised_agents

if TYPE_CHECKING:
    from protocolscope.runs.checkpoint import Checkpoint


def play_unwrapped(checkpoint: Checkpoint, n_episodes: int = 100, seed: int = 0,
                   split: str = "test") -> dict[str, Any]:
    """Play ``n_episodes`` of the original environment with the checkpoint's agents.

    Returns
    -------
    dict
        ``env_return`` (mean team return, the environment's own rewards),
        ``mean_reward`` and ``normalised_reward`` (the game's convention: the return
        minus ``reference_low``, divided by the oracle), ``returns`` (per episode),
        ``episodes``, ``seed``, ``split``.
    """
    game = checkpoint.game
    require(isinstance(game, ParallelEnvGame),
            f"play_unwrapped needs a wrapped PettingZoo environment, not {game.name!r}")
    require(isinstance(n_episodes, int) and n_episodes > 0,
            f"episodes must be a positive integer, got {n_episodes!r}")
    env = game.declaration.make(**game.env_kwargs())
    policies = decentralised_agents(checkpoint)
    names = game.agent_names
    seeds = game.episode_seeds(n_episodes, torch.Generator().manual_seed(seed), split)
    mask = game.legal_moves.numpy().astype(np.int8)  # (n, |U|): every agent stays live
    returns = []
    for episode_seed in seeds:
        observations, _ = env.reset(seed=episode_seed)
        for policy in policies:
            policy.reset()
        total, t = 0.0, 0
        while env.agents and t < game.n_steps:
            raw = np.zeros((1, game.n_agents, max(game.obs_dims)), dtype=np.float32)
            game._raw(observations, raw[0])
            raw_t = torch.from_numpy(raw)
            private = game.view(raw_t)[0].numpy()
            heard = game.heard_bits(raw_t)[0].numpy()
            actions = torch.zeros(1, game.n_agents, dtype=torch.long)
            messages = torch.zeros(1, game.n_agents, game.message_bits)
            for a, policy in enumerate(policies):
                out = policy.act({"observation": private[a], "messages": heard[a],
                                  "action_mask": mask[a], "step": np.int64(t)})
                actions[0, a] = out["action"]
                messages[0, a] = torch.from_numpy(out["message"].astype(np.float32))
            if game.scripted_speakers:  # as the game's step plays them
                messages = game.script(raw_t)
            env_actions = game.env_actions(actions, messages)[0].tolist()
            observations, rewards, _, _, _ = env.step(
                {name: env_actions[a] for a, name in enumerate(names) if name in env.agents})
            total += sum(rewards.values()) / len(rewards) if rewards else 0.0
            t += 1
        returns.append(total)
    env_return = float(np.mean(returns))
    mean = env_return - game.reference_low
    return {"env_return": env_return, "mean_reward": mean,
            "normalised_reward": mean / game.oracle_reward(), "returns": returns,
            "episodes": n_episodes, "seed": seed, "split": split}

